// RAII HDF5 wrapper (see include/guard/io/hdf5.h).
#include "guard/io/hdf5.h"
#include "io/hdf5_journal.h"

#include <hdf5.h>
#include <unistd.h>

#include <algorithm>
#include <cstring>
#include <limits>
#include <mutex>
#include <sstream>

namespace guard::io {
namespace {

// Silences HDF5's automatic error stack printing once per process.
void quiet_hdf5() {
  static std::once_flag once;
  std::call_once(once, [] { H5Eset_auto2(H5E_DEFAULT, nullptr, nullptr); });
}

// The deepest HDF5 error description on the current stack ("" when none).
std::string hdf5_reason() {
  std::string msg;
  auto walk = [](unsigned n, const H5E_error2_t* err, void* data) -> herr_t {
    auto* out = static_cast<std::string*>(data);
    if (out->empty() && err->desc && *err->desc) *out = err->desc;  // upward walk: first = deepest
    return 0;
  };
  H5Ewalk2(H5E_DEFAULT, H5E_WALK_UPWARD, walk, &msg);
  H5Eclear2(H5E_DEFAULT);
  return msg.empty() ? std::string() : " (" + msg + ")";
}

[[noreturn]] void fail(const std::string& what) { throw Hdf5Error(what); }

// HDF5 locks a file while a process has it open (shared for readers, exclusive for a writer);
// its own message ("unable to lock file, errno = 11") does not say who holds it.
std::string with_lock_hint(const std::string& reason) {
  if (reason.find("unable to lock file") == std::string::npos) return reason;
  return reason + ": another process (or another open handle in this one) has the file open (a writer "
                  "excludes every other opener); wait for it to finish or stop it";
}

std::string shape_str(const std::vector<std::int64_t>& s) {
  std::ostringstream os;
  os << "[";
  for (std::size_t i = 0; i < s.size(); ++i) os << (i ? ", " : "") << s[i];
  os << "]";
  return os.str();
}

hid_t mem_type(DType dt) {
  switch (dt) {
    case DType::kFloat32: return H5T_NATIVE_FLOAT;
    case DType::kFloat64: return H5T_NATIVE_DOUBLE;
    case DType::kInt32: return H5T_NATIVE_INT32;
    case DType::kInt64: return H5T_NATIVE_INT64;
    case DType::kUInt8: return H5T_NATIVE_UINT8;
  }
  return -1;
}

hid_t file_type(DType dt) {
  switch (dt) {
    case DType::kFloat32: return H5T_IEEE_F32LE;
    case DType::kFloat64: return H5T_IEEE_F64LE;
    case DType::kInt32: return H5T_STD_I32LE;
    case DType::kInt64: return H5T_STD_I64LE;
    case DType::kUInt8: return H5T_STD_U8LE;
  }
  return -1;
}

// Classifies a stored datatype; false when it is none of DType.
bool classify(hid_t type, DType* out) {
  const H5T_class_t cls = H5Tget_class(type);
  const std::size_t size = H5Tget_size(type);
  if (cls == H5T_FLOAT) {
    if (size == 4) { *out = DType::kFloat32; return true; }
    if (size == 8) { *out = DType::kFloat64; return true; }
  } else if (cls == H5T_INTEGER) {
    const bool is_signed = H5Tget_sign(type) == H5T_SGN_2;
    if (!is_signed && size == 1) { *out = DType::kUInt8; return true; }
    if (is_signed && size == 4) { *out = DType::kInt32; return true; }
    if (is_signed && size == 8) { *out = DType::kInt64; return true; }
  }
  return false;
}

std::string describe_type(hid_t type) {
  DType dt;
  if (classify(type, &dt)) return dtype_name(dt);
  switch (H5Tget_class(type)) {
    case H5T_INTEGER: return "integer of " + std::to_string(H5Tget_size(type)) + " bytes";
    case H5T_FLOAT: return "float of " + std::to_string(H5Tget_size(type)) + " bytes";
    case H5T_STRING: return "string";
    case H5T_COMPOUND: return "compound";
    default: return "an unsupported type";
  }
}

std::vector<hsize_t> to_hsize(const std::vector<std::int64_t>& s) {
  return std::vector<hsize_t>(s.begin(), s.end());
}

// Creates a link-creation property list that creates missing intermediate groups.
Handle intermediate_lcpl() {
  Handle lcpl(H5Pcreate(H5P_LINK_CREATE));
  H5Pset_create_intermediate_group(lcpl.id(), 1);
  return lcpl;
}

}  // namespace

const char* dtype_name(DType dtype) {
  switch (dtype) {
    case DType::kFloat32: return "float32";
    case DType::kFloat64: return "float64";
    case DType::kInt32: return "int32";
    case DType::kInt64: return "int64";
    case DType::kUInt8: return "uint8";
  }
  return "?";
}

std::vector<std::string> DatasetOptions::problems(std::size_t rank) const {
  std::vector<std::string> out;
  if (gzip_level < -1 || gzip_level > 9)
    out.push_back("gzip_level must be -1 (off) or 0..9, got " + std::to_string(gzip_level));
  if (!chunk.empty() && chunk.size() != rank)
    out.push_back("chunk rank " + std::to_string(chunk.size()) + " differs from data rank " +
                  std::to_string(rank));
  for (auto c : chunk)
    if (c <= 0) out.push_back("chunk extents must be > 0, got " + shape_str(chunk));
  if ((extendable || gzip_level >= 0 || !chunk.empty()) && rank == 0)
    out.push_back("a scalar dataset cannot be chunked, compressed or extendable");
  return out;
}

// ---------------------------------------------------------------- Handle

Handle& Handle::operator=(Handle&& o) noexcept {
  if (this != &o) {
    reset();
    id_ = std::exchange(o.id_, -1);
  }
  return *this;
}

void Handle::reset() {
  if (id_ < 0) return;
  const hid_t id = static_cast<hid_t>(id_);
  id_ = -1;
  if (H5Iis_valid(id) <= 0) return;
  switch (H5Iget_type(id)) {
    case H5I_FILE: H5Fclose(id); break;
    case H5I_GROUP: H5Gclose(id); break;
    case H5I_DATASET: H5Dclose(id); break;
    case H5I_ATTR: H5Aclose(id); break;
    case H5I_DATASPACE: H5Sclose(id); break;
    case H5I_DATATYPE: H5Tclose(id); break;
    case H5I_GENPROP_LST: H5Pclose(id); break;
    default: H5Idec_ref(id); break;
  }
}

// ---------------------------------------------------------------- Hdf5Object

std::string Hdf5Object::where() const { return file_ + ": " + path_ + ": "; }

std::string Hdf5Object::where(const std::string& child) const {
  return file_ + ": " + child_path(child) + ": ";
}

std::string Hdf5Object::child_path(const std::string& rel) const {
  if (!rel.empty() && rel[0] == '/') return rel;
  if (path_ == "/") return "/" + rel;
  return path_ + "/" + rel;
}

namespace {

Handle open_attr(hid_t obj, const std::string& key, const std::string& where) {
  quiet_hdf5();
  const htri_t ex = H5Aexists(obj, key.c_str());
  if (ex <= 0) fail(where + "missing attribute '" + key + "'");
  Handle a(H5Aopen(obj, key.c_str(), H5P_DEFAULT));
  if (!a.valid()) fail(where + "cannot open attribute '" + key + "'" + hdf5_reason());
  return a;
}

void write_scalar_attr(hid_t obj, const std::string& key, hid_t ftype, hid_t mtype,
                       const void* value, const std::string& where) {
  quiet_hdf5();
  if (H5Aexists(obj, key.c_str()) > 0) H5Adelete(obj, key.c_str());
  Handle space(H5Screate(H5S_SCALAR));
  Handle a(H5Acreate2(obj, key.c_str(), ftype, space.id(), H5P_DEFAULT, H5P_DEFAULT));
  if (!a.valid()) fail(where + "cannot create attribute '" + key + "'" + hdf5_reason());
  if (H5Awrite(a.id(), mtype, value) < 0)
    fail(where + "cannot write attribute '" + key + "'" + hdf5_reason());
}

}  // namespace

void Hdf5Object::set_attr(const std::string& key, const std::string& value) {
  Handle t(H5Tcopy(H5T_C_S1));
  H5Tset_size(t.id(), H5T_VARIABLE);
  H5Tset_cset(t.id(), H5T_CSET_UTF8);
  const char* p = value.c_str();
  write_scalar_attr(id(), key, t.id(), t.id(), &p, where());
}

void Hdf5Object::set_attr(const std::string& key, std::int64_t value) {
  write_scalar_attr(id(), key, H5T_STD_I64LE, H5T_NATIVE_INT64, &value, where());
}

void Hdf5Object::set_attr(const std::string& key, double value) {
  write_scalar_attr(id(), key, H5T_IEEE_F64LE, H5T_NATIVE_DOUBLE, &value, where());
}

bool Hdf5Object::has_attr(const std::string& key) const {
  quiet_hdf5();
  const htri_t ex = H5Aexists(id(), key.c_str());
  if (ex < 0) fail(where() + "cannot query attribute '" + key + "'" + hdf5_reason());
  return ex > 0;
}

std::vector<std::string> Hdf5Object::attr_names() const {
  quiet_hdf5();
  std::vector<std::string> names;
  auto cb = [](hid_t, const char* name, const H5A_info_t*, void* data) -> herr_t {
    static_cast<std::vector<std::string>*>(data)->emplace_back(name);
    return 0;
  };
  hsize_t idx = 0;
  if (H5Aiterate2(id(), H5_INDEX_NAME, H5_ITER_INC, &idx, cb, &names) < 0)
    fail(where() + "cannot list attributes" + hdf5_reason());
  return names;
}

std::string Hdf5Object::attr_string(const std::string& key) const {
  Handle a = open_attr(id(), key, where());
  Handle t(H5Aget_type(a.id()));
  if (H5Tget_class(t.id()) != H5T_STRING)
    fail(where() + "attribute '" + key + "': expected a string, found " + describe_type(t.id()));
  Handle space(H5Aget_space(a.id()));
  if (H5Sget_simple_extent_npoints(space.id()) != 1)
    fail(where() + "attribute '" + key + "': expected a scalar string");
  if (H5Tis_variable_str(t.id()) > 0) {
    Handle mt(H5Tcopy(H5T_C_S1));
    H5Tset_size(mt.id(), H5T_VARIABLE);
    H5Tset_cset(mt.id(), H5Tget_cset(t.id()));
    char* p = nullptr;
    if (H5Aread(a.id(), mt.id(), &p) < 0)
      fail(where() + "attribute '" + key + "': cannot read" + hdf5_reason());
    std::string s = p ? p : "";
    H5free_memory(p);
    return s;
  }
  const std::size_t n = H5Tget_size(t.id());
  std::string buf(n, '\0');
  if (H5Aread(a.id(), t.id(), buf.data()) < 0)
    fail(where() + "attribute '" + key + "': cannot read" + hdf5_reason());
  buf.resize(std::strlen(buf.c_str()));  // fixed-length strings are NUL/space padded
  while (!buf.empty() && buf.back() == ' ') buf.pop_back();
  return buf;
}

std::int64_t Hdf5Object::attr_int64(const std::string& key) const {
  Handle a = open_attr(id(), key, where());
  Handle t(H5Aget_type(a.id()));
  if (H5Tget_class(t.id()) != H5T_INTEGER)
    fail(where() + "attribute '" + key + "': expected an integer, found " + describe_type(t.id()));
  Handle space(H5Aget_space(a.id()));
  if (H5Sget_simple_extent_npoints(space.id()) != 1)
    fail(where() + "attribute '" + key + "': expected a scalar integer");
  std::int64_t v = 0;
  if (H5Aread(a.id(), H5T_NATIVE_INT64, &v) < 0)
    fail(where() + "attribute '" + key + "': cannot read" + hdf5_reason());
  return v;
}

double Hdf5Object::attr_double(const std::string& key) const {
  Handle a = open_attr(id(), key, where());
  Handle t(H5Aget_type(a.id()));
  const H5T_class_t cls = H5Tget_class(t.id());
  if (cls != H5T_FLOAT && cls != H5T_INTEGER)
    fail(where() + "attribute '" + key + "': expected a number, found " + describe_type(t.id()));
  Handle space(H5Aget_space(a.id()));
  if (H5Sget_simple_extent_npoints(space.id()) != 1)
    fail(where() + "attribute '" + key + "': expected a scalar number");
  double v = 0;
  if (H5Aread(a.id(), H5T_NATIVE_DOUBLE, &v) < 0)
    fail(where() + "attribute '" + key + "': cannot read" + hdf5_reason());
  return v;
}

void Hdf5Object::remove_attr(const std::string& key) {
  if (!has_attr(key)) return;
  if (H5Adelete(id(), key.c_str()) < 0)
    fail(where() + "cannot delete attribute '" + key + "'" + hdf5_reason());
}

bool Hdf5Object::is_complete() const {
  if (!has_attr(kCompleteAttr)) return false;
  Handle a(H5Aopen(id(), kCompleteAttr, H5P_DEFAULT));
  Handle t(H5Aget_type(a.id()));
  if (H5Tget_class(t.id()) != H5T_INTEGER) return false;
  return attr_int64(kCompleteAttr) == 1;
}

// ---------------------------------------------------------------- Hdf5Dataset

std::size_t Hdf5Dataset::element_count(const std::vector<std::int64_t>& shape) {
  std::size_t n = 1;
  for (auto d : shape)
    if (d == 0) return 0;
  for (auto d : shape) {
    if (d < 0) throw Hdf5Error("shape " + shape_str(shape) + ": negative extent");
    if (n > std::numeric_limits<std::size_t>::max() / static_cast<std::size_t>(d))
      throw Hdf5Error("shape " + shape_str(shape) + ": more elements than a size_t holds");
    n *= static_cast<std::size_t>(d);
  }
  return n;
}

std::uint64_t Hdf5Dataset::storage_bytes() const { return static_cast<std::uint64_t>(H5Dget_storage_size(id())); }

void Hdf5Dataset::check_stored(const std::vector<std::int64_t>& shape, std::size_t element_size) const {
  std::size_t n = 0;
  try {
    n = element_count(shape);
  } catch (const Hdf5Error& e) {
    fail(where() + e.what());
  }
  if (n == 0) return;
  if (n > std::numeric_limits<std::size_t>::max() / element_size)
    fail(where() + "shape " + shape_str(shape) + ": more bytes than memory can address");
  const double declared = static_cast<double>(n) * static_cast<double>(element_size);
  const double stored = static_cast<double>(storage_bytes());
  constexpr double kMaxRatio = 1100.0, kSlack = 1 << 20;  // deflate expands at most ~1032x
  if (declared > kMaxRatio * stored + kSlack)
    fail(where() + "declares shape " + shape_str(shape) + " (" + std::to_string(static_cast<long long>(declared / 1e6)) +
         " MB) but stores " + std::to_string(static_cast<long long>(stored)) +
         " bytes: unwritten or damaged data, not read");
}

std::vector<std::int64_t> Hdf5Dataset::shape() const {
  Handle space(H5Dget_space(id()));
  const int rank = H5Sget_simple_extent_ndims(space.id());
  if (rank < 0) fail(where() + "cannot read the dataspace" + hdf5_reason());
  std::vector<hsize_t> dims(static_cast<std::size_t>(rank));
  H5Sget_simple_extent_dims(space.id(), dims.data(), nullptr);
  return std::vector<std::int64_t>(dims.begin(), dims.end());
}

DType Hdf5Dataset::dtype() const {
  Handle t(H5Dget_type(id()));
  DType dt;
  if (!classify(t.id(), &dt))
    fail(where() + "expected one of float32/float64/int32/int64/uint8, found " + describe_type(t.id()));
  return dt;
}

void Hdf5Dataset::read_raw(DType want, void* out, std::size_t n) const {
  const DType have = dtype();
  if (have != want)
    fail(where() + "expected dtype " + dtype_name(want) + ", found " + dtype_name(have));
  if (n == 0) return;
  if (H5Dread(id(), mem_type(want), H5S_ALL, H5S_ALL, H5P_DEFAULT, out) < 0)
    fail(where() + "read failed" + hdf5_reason());
}

void Hdf5Dataset::check_rows(const std::vector<std::int64_t>& shape, std::int64_t row0,
                             std::int64_t n_rows) const {
  if (shape.empty()) fail(where() + "expected rank >= 1 to read rows, found a scalar");
  if (row0 < 0 || n_rows < 0 || row0 + n_rows > shape[0])
    fail(where() + "rows [" + std::to_string(row0) + ", " + std::to_string(row0 + n_rows) +
         ") out of range for shape " + shape_str(shape));
}

void Hdf5Dataset::read_rows_raw(DType want, std::int64_t row0, std::int64_t n_rows, void* out) const {
  const DType have = dtype();
  if (have != want)
    fail(where() + "expected dtype " + dtype_name(want) + ", found " + dtype_name(have));
  if (n_rows == 0) return;
  std::vector<hsize_t> dims = to_hsize(shape());
  Handle fspace(H5Dget_space(id()));
  std::vector<hsize_t> start(dims.size(), 0), count = dims;
  start[0] = static_cast<hsize_t>(row0);
  count[0] = static_cast<hsize_t>(n_rows);
  H5Sselect_hyperslab(fspace.id(), H5S_SELECT_SET, start.data(), nullptr, count.data(), nullptr);
  Handle mspace(H5Screate_simple(static_cast<int>(count.size()), count.data(), nullptr));
  if (H5Dread(id(), mem_type(want), mspace.id(), fspace.id(), H5P_DEFAULT, out) < 0)
    fail(where() + "read failed" + hdf5_reason());
}

void Hdf5Dataset::append_raw(DType dt, const void* data, const std::vector<std::int64_t>& rows_shape) {
  const DType have = dtype();
  if (have != dt) fail(where() + "append: expected dtype " + std::string(dtype_name(have)) + ", given " + dtype_name(dt));
  std::vector<std::int64_t> cur = shape();
  if (rows_shape.size() != cur.size() || cur.empty())
    fail(where() + "append: expected rows of rank " + std::to_string(cur.size()) + ", given shape " +
         shape_str(rows_shape));
  for (std::size_t i = 1; i < cur.size(); ++i)
    if (rows_shape[i] != cur[i])
      fail(where() + "append: expected rows shaped [k" +
           shape_str(std::vector<std::int64_t>(cur.begin() + 1, cur.end())).replace(0, 1, ", ") +
           ", given " + shape_str(rows_shape));
  if (rows_shape[0] == 0) return;
  std::vector<hsize_t> newdims = to_hsize(cur);
  newdims[0] += static_cast<hsize_t>(rows_shape[0]);
  if (H5Dset_extent(id(), newdims.data()) < 0)
    fail(where() + "append: cannot extend (was the dataset created extendable?)" + hdf5_reason());
  Handle fspace(H5Dget_space(id()));
  std::vector<hsize_t> start(cur.size(), 0), count = to_hsize(rows_shape);
  start[0] = static_cast<hsize_t>(cur[0]);
  H5Sselect_hyperslab(fspace.id(), H5S_SELECT_SET, start.data(), nullptr, count.data(), nullptr);
  Handle mspace(H5Screate_simple(static_cast<int>(count.size()), count.data(), nullptr));
  if (H5Dwrite(id(), mem_type(dt), mspace.id(), fspace.id(), H5P_DEFAULT, data) < 0)
    fail(where() + "append: write failed" + hdf5_reason());
}

// ---------------------------------------------------------------- Hdf5Group

bool Hdf5Group::exists(const std::string& path) const {
  quiet_hdf5();
  if (path.empty() || path == "/") return true;
  // H5Lexists requires each intermediate link to exist: check prefix by prefix.
  std::string prefix;
  std::size_t pos = 0;
  if (path[0] == '/') { prefix = "/"; pos = 1; }
  while (pos <= path.size()) {
    std::size_t next = path.find('/', pos);
    if (next == std::string::npos) next = path.size();
    std::string part = path.substr(pos, next - pos);
    if (!part.empty()) {
      prefix += (prefix.empty() || prefix.back() == '/') ? part : "/" + part;
      if (H5Lexists(id(), prefix.c_str(), H5P_DEFAULT) <= 0) { H5Eclear2(H5E_DEFAULT); return false; }
      if (H5Oexists_by_name(id(), prefix.c_str(), H5P_DEFAULT) <= 0) { H5Eclear2(H5E_DEFAULT); return false; }
    }
    pos = next + 1;
  }
  return true;
}

namespace {
H5O_type_t object_type(hid_t loc, const std::string& path) {
  H5O_info_t info;
  if (H5Oget_info_by_name(loc, path.c_str(), &info, H5P_DEFAULT) < 0) {
    H5Eclear2(H5E_DEFAULT);
    return H5O_TYPE_UNKNOWN;
  }
  return info.type;
}
}  // namespace

bool Hdf5Group::has_group(const std::string& path) const {
  return exists(path) && object_type(id(), path) == H5O_TYPE_GROUP;
}

bool Hdf5Group::has_dataset(const std::string& path) const {
  return exists(path) && object_type(id(), path) == H5O_TYPE_DATASET;
}

Hdf5Group Hdf5Group::create_group(const std::string& path) {
  quiet_hdf5();
  if (exists(path)) fail(where(path) + "cannot create group: the path already exists");
  Handle lcpl = intermediate_lcpl();
  Handle g(H5Gcreate2(id(), path.c_str(), lcpl.id(), H5P_DEFAULT, H5P_DEFAULT));
  if (!g.valid()) fail(where(path) + "cannot create group" + hdf5_reason());
  return Hdf5Group(std::move(g), file_, child_path(path));
}

Hdf5Group Hdf5Group::open_group(const std::string& path) const {
  quiet_hdf5();
  if (!exists(path)) fail(where(path) + "expected a group, but the path does not exist");
  if (object_type(id(), path) != H5O_TYPE_GROUP) fail(where(path) + "expected a group, found a dataset or other object");
  Handle g(H5Gopen2(id(), path.c_str(), H5P_DEFAULT));
  if (!g.valid()) fail(where(path) + "cannot open group" + hdf5_reason());
  return Hdf5Group(std::move(g), file_, child_path(path));
}

Hdf5Group Hdf5Group::require_group(const std::string& path) {
  return has_group(path) ? open_group(path) : create_group(path);
}

std::vector<std::string> Hdf5Group::list_children(bool groups) const {
  quiet_hdf5();
  struct Ctx { std::vector<std::string> names; bool groups; };
  Ctx ctx{{}, groups};
  auto cb = [](hid_t loc, const char* name, const H5L_info_t*, void* data) -> herr_t {
    auto* c = static_cast<Ctx*>(data);
    H5O_info_t info;
    if (H5Oget_info_by_name(loc, name, &info, H5P_DEFAULT) < 0) { H5Eclear2(H5E_DEFAULT); return 0; }
    if ((c->groups && info.type == H5O_TYPE_GROUP) || (!c->groups && info.type == H5O_TYPE_DATASET))
      c->names.emplace_back(name);
    return 0;
  };
  hsize_t idx = 0;
  if (H5Literate(id(), H5_INDEX_NAME, H5_ITER_INC, &idx, cb, &ctx) < 0)
    fail(where() + "cannot list children" + hdf5_reason());
  std::sort(ctx.names.begin(), ctx.names.end());
  return ctx.names;
}

std::vector<std::string> Hdf5Group::list_groups() const { return list_children(true); }

std::vector<std::string> Hdf5Group::list_links() const {
  quiet_hdf5();
  std::vector<std::string> names;
  auto cb = [](hid_t, const char* name, const H5L_info_t*, void* data) -> herr_t {
    static_cast<std::vector<std::string>*>(data)->emplace_back(name);
    return 0;
  };
  hsize_t idx = 0;
  if (H5Literate(id(), H5_INDEX_NAME, H5_ITER_INC, &idx, cb, &names) < 0)
    fail(where() + "cannot list links" + hdf5_reason());
  std::sort(names.begin(), names.end());
  return names;
}

void Hdf5Group::move(const std::string& from, const std::string& to) {
  quiet_hdf5();
  if (H5Lexists(id(), from.c_str(), H5P_DEFAULT) <= 0) {
    H5Eclear2(H5E_DEFAULT);
    fail(where(from) + "cannot rename: the path does not exist");
  }
  if (exists(to)) fail(where(to) + "cannot rename " + from + " to it: the path already exists");
  if (H5Lmove(id(), from.c_str(), id(), to.c_str(), H5P_DEFAULT, H5P_DEFAULT) < 0)
    fail(where(from) + "cannot rename to " + to + hdf5_reason());
}
std::vector<std::string> Hdf5Group::list_datasets() const { return list_children(false); }

void Hdf5Group::remove(const std::string& path) {
  quiet_hdf5();
  if (!exists(path)) {
    // a link whose object no longer opens (a torn write) still names something to delete
    const auto slash = path.rfind('/');
    const bool parent_ok = slash == std::string::npos || exists(path.substr(0, slash));
    const bool link = parent_ok && H5Lexists(id(), path.c_str(), H5P_DEFAULT) > 0;
    H5Eclear2(H5E_DEFAULT);
    if (!link) fail(where(path) + "cannot remove: the path does not exist");
  }
  if (H5Ldelete(id(), path.c_str(), H5P_DEFAULT) < 0) fail(where(path) + "cannot remove" + hdf5_reason());
}

void Hdf5Group::check_size(const std::string& path, std::size_t n, const std::vector<std::int64_t>& shape) const {
  for (auto d : shape)
    if (d < 0) fail(where(path) + "expected non-negative extents, given shape " + shape_str(shape));
  const std::size_t want = Hdf5Dataset::element_count(shape);
  if (n != want)
    fail(where(path) + "expected " + std::to_string(want) + " elements for shape " + shape_str(shape) +
         ", given " + std::to_string(n));
}

Hdf5Dataset Hdf5Group::write_raw(const std::string& path, DType dt, const void* data,
                                 const std::vector<std::int64_t>& shape, const DatasetOptions& options) {
  quiet_hdf5();
  for (auto d : shape)
    if (d < 0) fail(where(path) + "expected non-negative extents, given shape " + shape_str(shape));
  const auto problems = options.problems(shape.size());
  if (!problems.empty()) fail(where(path) + "invalid dataset options: " + problems.front());
  if (exists(path)) fail(where(path) + "cannot write dataset: the path already exists");

  const std::vector<hsize_t> dims = to_hsize(shape);
  Handle space;
  if (shape.empty()) {
    space = Handle(H5Screate(H5S_SCALAR));
  } else if (options.extendable) {
    std::vector<hsize_t> maxdims = dims;
    maxdims[0] = H5S_UNLIMITED;
    space = Handle(H5Screate_simple(static_cast<int>(dims.size()), dims.data(), maxdims.data()));
  } else {
    space = Handle(H5Screate_simple(static_cast<int>(dims.size()), dims.data(), nullptr));
  }
  Handle dcpl(H5Pcreate(H5P_DATASET_CREATE));
  const bool chunked = options.extendable || options.gzip_level >= 0 || !options.chunk.empty();
  if (chunked) {
    std::vector<hsize_t> chunk;
    if (!options.chunk.empty()) {
      chunk = to_hsize(options.chunk);
    } else {
      // default chunk: one row (all trailing dims) times enough rows for ~64 KiB
      chunk = dims;
      std::size_t row_bytes = H5Tget_size(file_type(dt));
      for (std::size_t i = 1; i < dims.size(); ++i) row_bytes *= std::max<hsize_t>(dims[i], 1);
      const hsize_t rows = std::max<hsize_t>(1, (64 * 1024) / std::max<std::size_t>(row_bytes, 1));
      chunk[0] = std::max<hsize_t>(1, std::min<hsize_t>(rows, std::max<hsize_t>(dims[0], 1)));
      for (std::size_t i = 1; i < chunk.size(); ++i) chunk[i] = std::max<hsize_t>(chunk[i], 1);
    }
    H5Pset_chunk(dcpl.id(), static_cast<int>(chunk.size()), chunk.data());
    if (options.gzip_level >= 0) {
      H5Pset_shuffle(dcpl.id());
      H5Pset_deflate(dcpl.id(), static_cast<unsigned>(options.gzip_level));
    }
  }
  Handle lcpl = intermediate_lcpl();
  Handle d(H5Dcreate2(id(), path.c_str(), file_type(dt), space.id(), lcpl.id(), dcpl.id(), H5P_DEFAULT));
  if (!d.valid()) fail(where(path) + "cannot create dataset" + hdf5_reason());
  if (Hdf5Dataset::element_count(shape) > 0 &&
      H5Dwrite(d.id(), mem_type(dt), H5S_ALL, H5S_ALL, H5P_DEFAULT, data) < 0)
    fail(where(path) + "write failed" + hdf5_reason());
  return Hdf5Dataset(std::move(d), file_, child_path(path));
}

Hdf5Dataset Hdf5Group::open_dataset(const std::string& path) const {
  quiet_hdf5();
  if (!exists(path)) fail(where(path) + "expected a dataset, but the path does not exist");
  if (object_type(id(), path) != H5O_TYPE_DATASET) fail(where(path) + "expected a dataset, found a group or other object");
  Handle d(H5Dopen2(id(), path.c_str(), H5P_DEFAULT));
  if (!d.valid()) fail(where(path) + "cannot open dataset" + hdf5_reason());
  return Hdf5Dataset(std::move(d), file_, child_path(path));
}

Hdf5Dataset Hdf5Group::open_dataset(const std::string& path, DType dtype, int rank) const {
  Hdf5Dataset d = open_dataset(path);
  const DType have = d.dtype();
  if (have != dtype)
    fail(where(path) + "expected dtype " + dtype_name(dtype) + ", found " + dtype_name(have));
  if (rank >= 0) {
    const auto s = d.shape();
    if (static_cast<int>(s.size()) != rank)
      fail(where(path) + "expected rank " + std::to_string(rank) + ", found rank " +
           std::to_string(s.size()) + " (shape " + shape_str(s) + ")");
  }
  return d;
}

// ---------------------------------------------------------------- Hdf5File

Hdf5File Hdf5File::open(const std::string& filename, FileMode mode) {
  quiet_hdf5();
  hid_t id = -1;
  bool writable = mode != FileMode::kReadOnly;
  auto file_exists = [&] {
    const htri_t r = H5Fis_hdf5(filename.c_str());
    H5Eclear2(H5E_DEFAULT);
    return r;
  };
  auto open_existing = [&](unsigned flags) {
    FILE* f = std::fopen(filename.c_str(), "rb");
    if (!f) fail(filename + ": cannot open: the file does not exist or is not readable");
    std::fclose(f);
    detail::recover_journal(filename);  // a killed writer's session is rolled back first
    Handle fapl(detail::journaled_fapl());
    if (!fapl.valid()) fail(filename + ": cannot set up the journaled file driver" + hdf5_reason());
    id = H5Fopen(filename.c_str(), flags, fapl.id());
    if (id < 0) {
      const std::string reason = hdf5_reason();
      if (file_exists() <= 0) fail(filename + ": expected an HDF5 file (bad signature or damaged metadata)" + reason);
      if (reason.find("unable to lock file") != std::string::npos)
        throw Hdf5BusyError(filename + ": cannot open" + with_lock_hint(reason));
      fail(filename + ": cannot open" + with_lock_hint(reason));
    }
  };
  auto create = [&] {
    Handle fapl(detail::journaled_fapl());
    if (!fapl.valid()) fail(filename + ": cannot set up the journaled file driver" + hdf5_reason());
    // track attribute/link creation order is not needed; the 1.8 format keeps h5py compatibility
    id = H5Fcreate(filename.c_str(), H5F_ACC_TRUNC, H5P_DEFAULT, fapl.id());
    // the file is truncated (under this process's lock): an old journal has nothing to restore
    if (id >= 0) ::unlink(detail::journal_path(filename).c_str());
    if (id < 0) {
      const std::string reason = hdf5_reason();
      if (reason.find("unable to lock file") != std::string::npos)
        throw Hdf5BusyError(filename + ": cannot create" + with_lock_hint(reason));
      fail(filename + ": cannot create" + with_lock_hint(reason));
    }
  };
  switch (mode) {
    case FileMode::kReadOnly: open_existing(H5F_ACC_RDONLY); break;
    case FileMode::kReadWrite: open_existing(H5F_ACC_RDWR); break;
    case FileMode::kCreate: create(); break;
    case FileMode::kCreateOrAppend: {
      FILE* f = std::fopen(filename.c_str(), "rb");
      if (f) {
        std::fclose(f);
        open_existing(H5F_ACC_RDWR);
      } else {
        create();
      }
      break;
    }
  }
  return Hdf5File(Handle(id), filename, writable);
}

void Hdf5File::flush() {
  if (!is_open()) fail(file_ + ": flush: the file is not open");
  if (!writable_) return;
  if (H5Fflush(id(), H5F_SCOPE_GLOBAL) < 0) fail(file_ + ": flush failed" + hdf5_reason());
}

void Hdf5File::close() {
  if (!is_open()) return;
  if (writable_ && H5Fflush(id(), H5F_SCOPE_GLOBAL) < 0) {
    const std::string reason = hdf5_reason();
    handle_.reset();
    fail(file_ + ": flush on close failed" + reason);
  }
  // the journaled driver commits when the file really closes (now, or when the last group or
  // dataset handle of it closes); a failed commit is reported, not swallowed
  const hid_t id = static_cast<hid_t>(handle_.release());
  if (H5Iis_valid(id) > 0 && H5Fclose(id) < 0) fail(file_ + ": close failed (the session may not be committed)" + hdf5_reason());
}

Hdf5File::~Hdf5File() {
  try {
    close();
  } catch (...) {
  }
}

Hdf5File& Hdf5File::operator=(Hdf5File&& o) noexcept {
  if (this != &o) {
    try {
      close();
    } catch (...) {
    }
    Hdf5Group::operator=(std::move(o));
    writable_ = o.writable_;
  }
  return *this;
}

}  // namespace guard::io
