// libFuzzer target: the safetensors reader (src/io/safetensors.cpp).
//
// The input is the whole file. It is parsed in memory (parse_safetensors) and
// through a per-process file in /dev/shm (read_safetensors_header,
// read_safetensors), and every path must agree. Findings (abort):
//   * any exception other than guard::io::SafetensorsError (the documented one);
//   * the three entry points disagreeing (one accepts what another rejects, or
//     they return different tensors);
//   * an accepted file whose tensors are inconsistent (data size != product of
//     the shape, unknown dtype, header entry that does not match the tensor);
//   * an accepted file that does not survive a round trip through the writer
//     (every tensor re-stored as F32, then parsed again, must give the same bits);
//   * crashes, ASan/UBSan reports and leaks (the sanitizers, libFuzzer).
#include <unistd.h>

#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <exception>
#include <fstream>
#include <map>
#include <string>
#include <vector>

#include "guard/io/safetensors.h"

namespace {

using guard::io::SafetensorsError;
using guard::io::StEntry;
using guard::io::StTensor;
using guard::io::Safetensors;

[[noreturn]] void finding(const std::string& what) {
  std::fprintf(stderr, "fuzz_safetensors: FINDING: %s\n", what.c_str());
  std::fflush(stderr);
  std::abort();
}

const std::string& temp_path() {
  static const std::string path = [] {
    const char* env = std::getenv("GUARD_FUZZ_TMPDIR");  // scripts/fuzz.sh: its work dir in /dev/shm
    const char* dir = env && *env ? env : access("/dev/shm", W_OK) == 0 ? "/dev/shm" : "/tmp";
    return std::string(dir) + "/guard_fuzz_safetensors_" + std::to_string(getpid()) + ".safetensors";
  }();
  return path;
}

struct TempFileRemover {
  ~TempFileRemover() { std::remove(temp_path().c_str()); }
} remover;

// Runs f; returns "" on success, the message of a SafetensorsError otherwise.
// Any other exception is a finding.
template <class F>
std::string run(const char* entry, F&& f, bool* ok) {
  try {
    f();
    *ok = true;
    return "";
  } catch (const SafetensorsError& e) {
    *ok = false;
    return e.what();
  } catch (const std::exception& e) {
    finding(std::string(entry) + " threw a non-SafetensorsError exception: " + e.what());
  } catch (...) {
    finding(std::string(entry) + " threw a non-std exception");
  }
}

bool same_bits(const std::vector<float>& a, const std::vector<float>& b) {
  return a.size() == b.size() && (a.empty() || std::memcmp(a.data(), b.data(), a.size() * sizeof(float)) == 0);
}

// Product of a shape with overflow detection (the harness must not rely on numel()).
bool safe_numel(const std::vector<std::int64_t>& shape, std::uint64_t* out) {
  std::uint64_t n = 1;
  for (auto d : shape) {
    if (d < 0) return false;
    const auto u = static_cast<std::uint64_t>(d);
    if (u != 0 && n > UINT64_MAX / u) return false;
    n *= u;
  }
  *out = n;
  return true;
}

void check_tensors(const Safetensors& st, const char* entry) {
  for (const auto& kv : st.tensors) {
    const StTensor& t = kv.second;
    std::uint64_t n = 0;
    if (!safe_numel(t.shape, &n)) finding(std::string(entry) + ": tensor '" + kv.first + "' has an invalid shape");
    if (n != t.data.size()) finding(std::string(entry) + ": tensor '" + kv.first + "' data size != product(shape)");
    if (guard::io::st_dtype_size(t.dtype) == 0) finding(std::string(entry) + ": tensor '" + kv.first + "' unknown dtype");
    if (kv.first == "__metadata__") finding(std::string(entry) + ": a tensor is named __metadata__");
  }
}

}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  const std::vector<std::uint8_t> bytes(data, data + size);

  // 1. In memory.
  Safetensors mem;
  bool mem_ok = false;
  const std::string mem_err = run("parse_safetensors", [&] { mem = guard::io::parse_safetensors(bytes, "fuzz"); }, &mem_ok);

  // 2. Through a file: the header alone, then everything.
  {
    std::ofstream f(temp_path(), std::ios::binary | std::ios::trunc);
    f.write(reinterpret_cast<const char*>(data), static_cast<std::streamsize>(size));
    if (!f) finding("cannot write " + temp_path());
  }
  std::map<std::string, StEntry> header;
  std::map<std::string, std::string> header_meta;
  bool header_ok = false;
  run("read_safetensors_header", [&] { header = guard::io::read_safetensors_header(temp_path(), &header_meta); },
      &header_ok);
  Safetensors file;
  bool file_ok = false;
  run("read_safetensors", [&] { file = guard::io::read_safetensors(temp_path()); }, &file_ok);

  if (mem_ok != file_ok)
    finding(std::string("parse_safetensors ") + (mem_ok ? "accepts" : "rejects") + " what read_safetensors " +
            (file_ok ? "accepts" : "rejects") + (mem_ok ? "" : " (" + mem_err + ")"));
  if (header_ok != file_ok)
    finding(std::string("read_safetensors_header ") + (header_ok ? "accepts" : "rejects") + " what read_safetensors " +
            (file_ok ? "accepts" : "rejects"));
  if (!mem_ok) return 0;

  // 3. Accepted: consistent, and the same through every entry point.
  check_tensors(mem, "parse_safetensors");
  check_tensors(file, "read_safetensors");
  if (mem.metadata != file.metadata || header_meta != mem.metadata) finding("metadata differ between entry points");
  if (mem.tensors.size() != file.tensors.size() || header.size() != mem.tensors.size())
    finding("tensor count differs between entry points");
  for (const auto& kv : mem.tensors) {
    auto f = file.tensors.find(kv.first);
    auto h = header.find(kv.first);
    if (f == file.tensors.end() || h == header.end()) finding("tensor '" + kv.first + "' missing from an entry point");
    if (f->second.dtype != kv.second.dtype || f->second.shape != kv.second.shape ||
        !same_bits(f->second.data, kv.second.data))
      finding("tensor '" + kv.first + "' differs between parse_safetensors and read_safetensors");
    if (h->second.dtype != kv.second.dtype || h->second.shape != kv.second.shape)
      finding("tensor '" + kv.first + "' header entry differs from the tensor");
    std::uint64_t n = 0;
    safe_numel(kv.second.shape, &n);
    if (h->second.end - h->second.begin != n * guard::io::st_dtype_size(kv.second.dtype))
      finding("tensor '" + kv.first + "' header byte range does not match shape x dtype");
    if (!mem.contains(kv.first)) finding("contains() misses '" + kv.first + "'");
  }

  // 4. Round trip through the writer (as F32: every float value is exact).
  std::map<std::string, StTensor> out;
  for (const auto& kv : mem.tensors) {
    StTensor t = kv.second;
    t.dtype = "F32";
    out.emplace(kv.first, std::move(t));
  }
  std::vector<std::uint8_t> again;
  bool ser_ok = false;
  const std::string ser_err = run("serialize_safetensors", [&] { again = guard::io::serialize_safetensors(out, mem.metadata); },
                                  &ser_ok);
  if (!ser_ok) finding("serialize_safetensors rejects what the reader accepted: " + ser_err);
  Safetensors back;
  bool back_ok = false;
  const std::string back_err = run("parse_safetensors (round trip)", [&] { back = guard::io::parse_safetensors(again, "again"); },
                                   &back_ok);
  if (!back_ok) finding("the writer's output does not parse: " + back_err);
  if (back.metadata != mem.metadata || back.tensors.size() != out.size()) finding("round trip changed the file");
  for (const auto& kv : out) {
    auto b = back.tensors.find(kv.first);
    if (b == back.tensors.end() || b->second.shape != kv.second.shape || !same_bits(b->second.data, kv.second.data))
      finding("round trip changed tensor '" + kv.first + "'");
  }
  return 0;
}
