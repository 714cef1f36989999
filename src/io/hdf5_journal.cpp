// Journaled POSIX driver (see hdf5_journal.h).
#include "io/hdf5_journal.h"

#include <fcntl.h>
#include <sys/file.h>
#include <sys/stat.h>
#include <unistd.h>

#include <cerrno>
#include <cstdint>
#include <cstring>
#include <mutex>
#include <utility>
#include <vector>

#include "guard/io/hdf5.h"

namespace guard::io::detail {
namespace {

// Journal layout: header {magic (8), old size (8)}, then records
// {offset (8), length (8), bytes (length), checksum (8)}; all little-endian host order.
constexpr char kMagic[8] = {'G', 'J', 'R', 'N', 'L', '0', '0', '1'};
constexpr std::size_t kHeader = 16;

std::uint64_t fnv1a(std::uint64_t h, const void* p, std::size_t n) {
  const auto* b = static_cast<const unsigned char*>(p);
  for (std::size_t i = 0; i < n; ++i) h = (h ^ b[i]) * 1099511628211ull;
  return h;
}

std::uint64_t record_checksum(std::uint64_t off, std::uint64_t len, const void* bytes) {
  std::uint64_t h = 1469598103934665603ull;
  h = fnv1a(h, &off, 8);
  h = fnv1a(h, &len, 8);
  return fnv1a(h, bytes, static_cast<std::size_t>(len));
}

bool pwrite_all(int fd, const void* buf, std::size_t n, off_t off) {
  const auto* p = static_cast<const char*>(buf);
  while (n > 0) {
    const ssize_t w = ::pwrite(fd, p, n, off);
    if (w < 0 && errno == EINTR) continue;
    if (w <= 0) return false;
    p += w;
    n -= static_cast<std::size_t>(w);
    off += w;
  }
  return true;
}

bool pread_all(int fd, void* buf, std::size_t n, off_t off) {
  auto* p = static_cast<char*>(buf);
  while (n > 0) {
    const ssize_t r = ::pread(fd, p, n, off);
    if (r < 0 && errno == EINTR) continue;
    if (r <= 0) return false;
    p += r;
    n -= static_cast<std::size_t>(r);
    off += r;
  }
  return true;
}

// The driver's per-file state; the public H5FD_t must come first.
struct JournalFile {
  H5FD_t pub;
  int fd = -1;
  haddr_t eoa = 0, eof = 0;
  dev_t dev = 0;
  ino_t ino = 0;
  bool writable = false;
  std::string name;
  // rollback journal of this session
  haddr_t old_size = 0;  // file size at open: bytes below it are copied before an overwrite
  int jfd = -1;
  off_t jend = 0;
  std::vector<std::pair<haddr_t, haddr_t>> saved;  // [begin, end) ranges already in the journal
};

void push_error(const char* func, hid_t minor, const std::string& what) {
  H5Epush2(H5E_DEFAULT, __FILE__, func, __LINE__, H5E_ERR_CLS, H5E_VFL, minor, "%s", what.c_str());
}

bool covered(const JournalFile& f, haddr_t b, haddr_t e) {
  for (const auto& r : f.saved)
    if (r.first <= b && e <= r.second) return true;
  return false;
}

// Copies the old bytes of [b, e) into the journal and syncs it, once per range.
bool save_old_bytes(JournalFile& f, haddr_t b, haddr_t e) {
  if (b >= e || covered(f, b, e)) return true;
  if (f.jfd < 0) {
    const std::string jp = journal_path(f.name);
    f.jfd = ::open(jp.c_str(), O_RDWR | O_CREAT | O_TRUNC | O_CLOEXEC, 0644);
    if (f.jfd < 0) {
      push_error("save_old_bytes", H5E_CANTOPENFILE, "cannot create the rollback journal " + jp + ": " + std::strerror(errno));
      return false;
    }
    char header[kHeader];
    std::memcpy(header, kMagic, 8);
    const std::uint64_t size = f.old_size;
    std::memcpy(header + 8, &size, 8);
    if (!pwrite_all(f.jfd, header, kHeader, 0)) {
      push_error("save_old_bytes", H5E_WRITEERROR, "cannot write the rollback journal " + jp + ": " + std::strerror(errno));
      return false;
    }
    f.jend = kHeader;
  }
  const std::uint64_t off = b, len = e - b;
  std::vector<char> rec(16 + len + 8);
  std::memcpy(rec.data(), &off, 8);
  std::memcpy(rec.data() + 8, &len, 8);
  {
    // bytes past the current end (after a shrink this session journaled) read as zeros: the
    // shrink's record, replayed later in the reverse order, restores them
    std::size_t got = 0;
    while (got < len) {
      const ssize_t r = ::pread(f.fd, rec.data() + 16 + got, static_cast<std::size_t>(len) - got, static_cast<off_t>(off + got));
      if (r < 0 && errno == EINTR) continue;
      if (r < 0) {
        push_error("save_old_bytes", H5E_READERROR, f.name + ": cannot read the bytes to journal: " + std::strerror(errno));
        return false;
      }
      if (r == 0) {
        std::memset(rec.data() + 16 + got, 0, static_cast<std::size_t>(len) - got);
        break;
      }
      got += static_cast<std::size_t>(r);
    }
  }
  const std::uint64_t sum = record_checksum(off, len, rec.data() + 16);
  std::memcpy(rec.data() + 16 + len, &sum, 8);
  if (!pwrite_all(f.jfd, rec.data(), rec.size(), f.jend) || ::fdatasync(f.jfd) != 0) {
    push_error("save_old_bytes", H5E_WRITEERROR, "cannot write the rollback journal of " + f.name + ": " + std::strerror(errno));
    return false;
  }
  f.jend += static_cast<off_t>(rec.size());
  f.saved.emplace_back(b, e);
  return true;
}

// Commit: the file's bytes reach the disk, then the journal goes.
bool commit(JournalFile& f) {
  if (f.jfd < 0) return true;
  bool ok = ::fsync(f.fd) == 0;
  ::close(f.jfd);
  f.jfd = -1;
  if (ok) ok = ::unlink(journal_path(f.name).c_str()) == 0;
  f.saved.clear();
  if (!ok) push_error("commit", H5E_WRITEERROR, f.name + ": cannot commit the session (sync or journal removal failed): " + std::strerror(errno));
  return ok;
}

H5FD_t* j_open(const char* name, unsigned flags, hid_t, haddr_t maxaddr) {
  int o = (flags & H5F_ACC_RDWR) ? O_RDWR : O_RDONLY;  // truncation waits for the lock (below)
  if (flags & H5F_ACC_CREAT) o |= O_CREAT;
  if (flags & H5F_ACC_EXCL) o |= O_EXCL;
  const int fd = ::open(name, o | O_CLOEXEC, 0644);
  if (fd < 0) {
    push_error("j_open", H5E_CANTOPENFILE, std::string("unable to open file: name = '") + name + "', errno = " +
                                               std::to_string(errno) + ", error message = '" + std::strerror(errno) + "'");
    return nullptr;
  }
  // the driver's own lock (whatever HDF5_USE_FILE_LOCKING says): a writer holds it exclusively for
  // the whole session, so a journal whose file nobody holds is hot
  if (::flock(fd, ((flags & H5F_ACC_RDWR) ? LOCK_EX : LOCK_SH) | LOCK_NB) != 0 && errno != ENOSYS) {
    const int e = errno;
    ::close(fd);
    push_error("j_open", H5E_CANTLOCKFILE, "unable to lock file, errno = " + std::to_string(e) + ", error message = '" +
                                               std::strerror(e) + "'");
    return nullptr;
  }
  if ((flags & H5F_ACC_TRUNC) && ::ftruncate(fd, 0) != 0) {
    const int e = errno;
    ::close(fd);
    push_error("j_open", H5E_CANTOPENFILE, std::string("unable to truncate file ") + name + ": " + std::strerror(e));
    return nullptr;
  }
  struct stat st;
  if (::fstat(fd, &st) != 0) {
    ::close(fd);
    push_error("j_open", H5E_BADFILE, std::string("unable to fstat file ") + name);
    return nullptr;
  }
  auto* f = new JournalFile();
  std::memset(&f->pub, 0, sizeof f->pub);
  f->fd = fd;
  f->eof = static_cast<haddr_t>(st.st_size);
  f->old_size = f->eof;
  f->dev = st.st_dev;
  f->ino = st.st_ino;
  f->writable = (flags & H5F_ACC_RDWR) != 0;
  f->name = name;
  (void)maxaddr;
  return &f->pub;
}

herr_t j_close_impl(H5FD_t* file) {
  auto* f = reinterpret_cast<JournalFile*>(file);
  const bool ok = commit(*f);
  ::close(f->fd);
  delete f;
  return ok ? 0 : -1;
}

int j_cmp(const H5FD_t* a, const H5FD_t* b) {
  const auto* x = reinterpret_cast<const JournalFile*>(a);
  const auto* y = reinterpret_cast<const JournalFile*>(b);
  if (x->dev != y->dev) return x->dev < y->dev ? -1 : 1;
  if (x->ino != y->ino) return x->ino < y->ino ? -1 : 1;
  return 0;
}

herr_t j_query(const H5FD_t*, unsigned long* flags) {
  *flags = H5FD_FEAT_AGGREGATE_METADATA | H5FD_FEAT_ACCUMULATE_METADATA | H5FD_FEAT_DATA_SIEVE |
           H5FD_FEAT_AGGREGATE_SMALLDATA | H5FD_FEAT_POSIX_COMPAT_HANDLE | H5FD_FEAT_DEFAULT_VFD_COMPATIBLE;
  return 0;
}

haddr_t j_get_eoa(const H5FD_t* file, H5FD_mem_t) { return reinterpret_cast<const JournalFile*>(file)->eoa; }

herr_t j_set_eoa(H5FD_t* file, H5FD_mem_t, haddr_t addr) {
  reinterpret_cast<JournalFile*>(file)->eoa = addr;
  return 0;
}

haddr_t j_get_eof(const H5FD_t* file, H5FD_mem_t) { return reinterpret_cast<const JournalFile*>(file)->eof; }

herr_t j_get_handle(H5FD_t* file, hid_t, void** handle) {
  *handle = &reinterpret_cast<JournalFile*>(file)->fd;
  return 0;
}

herr_t j_read(H5FD_t* file, H5FD_mem_t, hid_t, haddr_t addr, size_t size, void* buf) {
  auto* f = reinterpret_cast<JournalFile*>(file);
  if (addr + size > f->eoa) {
    push_error("j_read", H5E_OVERFLOW, f->name + ": read past the end of the allocated space");
    return -1;
  }
  auto* p = static_cast<char*>(buf);
  while (size > 0) {
    const ssize_t r = ::pread(f->fd, p, size, static_cast<off_t>(addr));
    if (r < 0 && errno == EINTR) continue;
    if (r < 0) {
      push_error("j_read", H5E_READERROR, f->name + ": read failed: " + std::strerror(errno));
      return -1;
    }
    if (r == 0) {  // past the end of the file: zeros, as the sec2 driver gives
      std::memset(p, 0, size);
      break;
    }
    p += r;
    size -= static_cast<std::size_t>(r);
    addr += static_cast<haddr_t>(r);
  }
  return 0;
}

herr_t j_write_impl(H5FD_t* file, haddr_t addr, size_t size, const void* buf) {
  auto* f = reinterpret_cast<JournalFile*>(file);
  if (addr + size > f->eoa) {
    push_error("j_write", H5E_OVERFLOW, f->name + ": write past the end of the allocated space");
    return -1;
  }
  if (addr < f->old_size && !save_old_bytes(*f, addr, std::min<haddr_t>(addr + size, f->old_size))) return -1;
  if (!pwrite_all(f->fd, buf, size, static_cast<off_t>(addr))) {
    push_error("j_write", H5E_WRITEERROR, f->name + ": write failed: " + std::strerror(errno));
    return -1;
  }
  f->eof = std::max<haddr_t>(f->eof, addr + size);
  return 0;
}

herr_t j_truncate_impl(H5FD_t* file) {
  auto* f = reinterpret_cast<JournalFile*>(file);
  if (f->eoa == f->eof) return 0;
  // bytes a shrink would drop are journaled like an overwrite
  if (f->eoa < f->old_size && !save_old_bytes(*f, f->eoa, f->old_size)) return -1;
  if (::ftruncate(f->fd, static_cast<off_t>(f->eoa)) != 0) {
    push_error("j_truncate", H5E_SEEKERROR, f->name + ": truncate failed: " + std::strerror(errno));
    return -1;
  }
  f->eof = f->eoa;
  return 0;
}

// The callbacks HDF5 calls: a C++ exception (bad_alloc in a large journal record) must not
// unwind through HDF5's C frames.
herr_t j_write(H5FD_t* file, H5FD_mem_t, hid_t, haddr_t addr, size_t size, const void* buf) {
  try {
    return j_write_impl(file, addr, size, buf);
  } catch (...) {
    push_error("j_write", H5E_WRITEERROR, "write failed: out of memory or internal error");
    return -1;
  }
}

herr_t j_truncate(H5FD_t* file, hid_t, hbool_t) {
  try {
    return j_truncate_impl(file);
  } catch (...) {
    push_error("j_truncate", H5E_SEEKERROR, "truncate failed: out of memory or internal error");
    return -1;
  }
}

herr_t j_close(H5FD_t* file) {
  try {
    return j_close_impl(file);
  } catch (...) {
    return -1;
  }
}

herr_t j_lock(H5FD_t* file, hbool_t rw) {
  auto* f = reinterpret_cast<JournalFile*>(file);
  if (::flock(f->fd, (rw ? LOCK_EX : LOCK_SH) | LOCK_NB) != 0) {
    if (errno == ENOSYS) return 0;  // file system without flock, as the sec2 driver treats it
    push_error("j_lock", H5E_CANTLOCKFILE, "unable to lock file, errno = " + std::to_string(errno) + ", error message = '" +
                                              std::strerror(errno) + "'");
    return -1;
  }
  return 0;
}

herr_t j_unlock(H5FD_t*) {
  return 0;  // the driver's own lock lasts until close (the journal relies on it)
}

H5FD_class_t make_class() {
  H5FD_class_t c;
  std::memset(&c, 0, sizeof c);
  c.name = "guard_journal";
  c.maxaddr = (static_cast<haddr_t>(1) << 62) - 1;
  c.fc_degree = H5F_CLOSE_WEAK;
  c.open = j_open;
  c.close = j_close;
  c.cmp = j_cmp;
  c.query = j_query;
  c.get_eoa = j_get_eoa;
  c.set_eoa = j_set_eoa;
  c.get_eof = j_get_eof;
  c.get_handle = j_get_handle;
  c.read = j_read;
  c.write = j_write;
  c.truncate = j_truncate;
  c.lock = j_lock;
  c.unlock = j_unlock;
  const H5FD_mem_t map[H5FD_MEM_NTYPES] = H5FD_FLMAP_DICHOTOMY;
  std::memcpy(c.fl_map, map, sizeof map);
  return c;
}

hid_t driver_id() {
  static const H5FD_class_t cls = make_class();
  static hid_t id = -1;
  static std::once_flag once;
  std::call_once(once, [] { id = H5FDregister(&cls); });
  return id;
}

}  // namespace

std::string journal_path(const std::string& filename) { return filename + ".journal"; }

hid_t journaled_fapl() {
  const hid_t fapl = H5Pcreate(H5P_FILE_ACCESS);
  const hid_t drv = driver_id();
  if (fapl < 0 || drv < 0 || H5Pset_driver(fapl, drv, nullptr) < 0) {
    if (fapl >= 0) H5Pclose(fapl);
    return -1;
  }
  return fapl;
}

bool recover_journal(const std::string& filename) {
  const std::string jp = journal_path(filename);
  struct stat st;
  if (::stat(jp.c_str(), &st) != 0) return false;
  auto fail = [&](const std::string& why) -> bool {
    throw Hdf5Error(filename + ": an interrupted write left " + jp + " and it cannot be played back (" + why +
                    "); open the file for writing once (e.g. with --resume) or restore it from a copy");
  };
  const int fd = ::open(filename.c_str(), O_RDWR | O_CLOEXEC);
  if (fd < 0) {
    if (errno == ENOENT) {  // the file is gone: the journal has nothing to restore
      ::unlink(jp.c_str());
      return false;
    }
    return fail(std::string("the file does not open for writing: ") + std::strerror(errno));
  }
  // a live writer holds the file's lock: its journal is not hot (without flock support nothing
  // can tell, so nothing is rolled back)
  if (::flock(fd, LOCK_EX | LOCK_NB) != 0) {
    ::close(fd);
    return false;
  }
  const int jfd = ::open(jp.c_str(), O_RDONLY | O_CLOEXEC);
  struct stat jst;
  if (jfd < 0 || ::fstat(jfd, &jst) != 0) {  // removed meanwhile by a committing writer
    if (jfd >= 0) ::close(jfd);
    ::close(fd);
    return false;
  }
  std::vector<char> j(static_cast<std::size_t>(jst.st_size));  // sized under the lock
  const bool read_ok = j.empty() || pread_all(jfd, j.data(), j.size(), 0);
  ::close(jfd);
  if (!read_ok) {
    ::close(fd);
    return fail("the journal does not read");
  }
  if (j.size() < kHeader || std::memcmp(j.data(), kMagic, 8) != 0) {
    // torn before its header was complete: no byte of the file was overwritten yet
    ::close(fd);
    ::unlink(jp.c_str());
    return false;
  }
  std::uint64_t old_size = 0;
  std::memcpy(&old_size, j.data() + 8, 8);
  // complete records, in order; a torn last record was never followed by its overwrite
  std::vector<std::pair<std::size_t, std::uint64_t>> recs;  // (offset in j of the record, its length)
  std::size_t pos = kHeader;
  while (pos + 16 <= j.size()) {
    std::uint64_t off = 0, len = 0, sum = 0;
    std::memcpy(&off, j.data() + pos, 8);
    std::memcpy(&len, j.data() + pos + 8, 8);
    if (len > j.size() || pos + 16 + len + 8 > j.size()) break;
    std::memcpy(&sum, j.data() + pos + 16 + len, 8);
    if (sum != record_checksum(off, len, j.data() + pos + 16)) break;
    recs.emplace_back(pos, len);
    pos += 16 + static_cast<std::size_t>(len) + 8;
  }
  for (auto it = recs.rbegin(); it != recs.rend(); ++it) {
    std::uint64_t off = 0;
    std::memcpy(&off, j.data() + it->first, 8);
    if (!pwrite_all(fd, j.data() + it->first + 16, static_cast<std::size_t>(it->second), static_cast<off_t>(off))) {
      ::close(fd);
      return fail(std::string("writing the old bytes back failed: ") + std::strerror(errno));
    }
  }
  if (::ftruncate(fd, static_cast<off_t>(old_size)) != 0 || ::fsync(fd) != 0) {
    ::close(fd);
    return fail(std::string("truncating to the old size failed: ") + std::strerror(errno));
  }
  ::close(fd);
  if (::unlink(jp.c_str()) != 0)
    return fail(std::string("the session was rolled back but the journal cannot be removed: ") + std::strerror(errno));
  return true;
}

}  // namespace guard::io::detail
