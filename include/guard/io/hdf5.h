// A small RAII wrapper over the HDF5 C API (libhdf5 1.10): files, groups by
// path, N-d numeric datasets with their shape, and scalar attributes. Torch-free,
// so the simulator, the rollout store and the evaluation tools can share it.
//
// Errors: every failure throws guard::io::Hdf5Error with one line naming the
// file, the object path and what was expected, e.g.
//   "demos.h5: /data/demo_3/actions: expected dtype int64, found float32".
// HDF5's own error printing is switched off the first time this wrapper is used.
//
// Crash safety: records (episodes, demos) are appended through
// guard/io/record_store.h, which writes each under a temporary name, marks it
// complete and renames it last, and sweeps what a killed writer left.
// Not thread-safe: Debian's libhdf5 is the serial build.
#pragma once

#include <cstddef>
#include <cstdint>
#include <stdexcept>
#include <string>
#include <utility>
#include <vector>

namespace guard::io {

// The one exception type of this wrapper; what() names file, object and expectation.
class Hdf5Error : public std::runtime_error {
 public:
  using std::runtime_error::runtime_error;
};

// Thrown by Hdf5File::open when another process holds the file's lock (a writer
// excludes every other process): the caller may wait and retry.
class Hdf5BusyError : public Hdf5Error {
 public:
  using Hdf5Error::Hdf5Error;
};

// Element types a dataset may hold (stored little-endian, native layout).
enum class DType { kFloat32, kFloat64, kInt32, kInt64, kUInt8 };

// Returns "float32", "float64", "int32", "int64" or "uint8".
const char* dtype_name(DType dtype);

// The DType of a C++ element type (float, double, int32_t, int64_t, uint8_t).
template <class T>
constexpr DType dtype_of();
template <> constexpr DType dtype_of<float>() { return DType::kFloat32; }
template <> constexpr DType dtype_of<double>() { return DType::kFloat64; }
template <> constexpr DType dtype_of<std::int32_t>() { return DType::kInt32; }
template <> constexpr DType dtype_of<std::int64_t>() { return DType::kInt64; }
template <> constexpr DType dtype_of<std::uint8_t>() { return DType::kUInt8; }

// How a file is opened.
enum class FileMode {
  kReadOnly,        // must exist; no writes
  kReadWrite,       // must exist
  kCreate,          // created, truncating an existing file
  kCreateOrAppend,  // opened read-write if it exists, created otherwise
};

// Storage layout of a new dataset. Default: contiguous, uncompressed.
struct DatasetOptions {
  std::vector<std::int64_t> chunk;  // chunk shape (same rank as the data); empty = contiguous unless gzip/extendable
  int gzip_level = -1;              // 0..9 enables deflate (chunked; chunk defaults to the whole first row block); -1 = off
  bool extendable = false;          // first dimension unlimited, so append() can grow it (chunked)

  // Lists every problem for data of the given rank; empty when valid.
  std::vector<std::string> problems(std::size_t rank) const;
};

// A dataset read back: the shape and the elements in row-major order.
template <class T>
struct Array {
  std::vector<std::int64_t> shape;  // (d0, d1, ...); empty for a scalar
  std::vector<T> data;              // prod(shape) elements, row-major
};

// Owns one HDF5 identifier (file, group, dataset, ...) and closes it once.
class Handle {
 public:
  Handle() = default;
  // Takes ownership of id (a negative id means "none").
  explicit Handle(std::int64_t id) : id_(id) {}
  ~Handle() { reset(); }
  Handle(const Handle&) = delete;
  Handle& operator=(const Handle&) = delete;
  Handle(Handle&& o) noexcept : id_(std::exchange(o.id_, -1)) {}
  Handle& operator=(Handle&& o) noexcept;
  // The raw hid_t (as int64), or -1.
  std::int64_t id() const { return id_; }
  // True when it holds an identifier.
  bool valid() const { return id_ >= 0; }
  // Closes the identifier now (idempotent).
  void reset();
  // Gives up ownership without closing; returns the identifier (or -1).
  std::int64_t release() { return std::exchange(id_, -1); }

 private:
  std::int64_t id_ = -1;
};

class Hdf5Group;

// A group or dataset that carries attributes. Keeps the file name and the
// absolute object path for error messages.
class Hdf5Object {
 public:
  // Absolute path inside the file ("/" for the root group).
  const std::string& path() const { return path_; }
  // Name of the file on disk.
  const std::string& file_name() const { return file_; }

  // Writes (or overwrites) a UTF-8 string attribute (variable length, read by h5py as str).
  void set_attr(const std::string& key, const std::string& value);
  // Writes a string attribute from a C string.
  void set_attr(const std::string& key, const char* value) { set_attr(key, std::string(value)); }
  // Writes (or overwrites) an int64 scalar attribute.
  void set_attr(const std::string& key, std::int64_t value);
  // Writes an int64 scalar attribute from an int.
  void set_attr(const std::string& key, int value) { set_attr(key, static_cast<std::int64_t>(value)); }
  // Writes (or overwrites) a float64 scalar attribute.
  void set_attr(const std::string& key, double value);
  // True when the attribute exists.
  bool has_attr(const std::string& key) const;
  // Names of all attributes, in creation order where tracked, else by name.
  std::vector<std::string> attr_names() const;
  // Reads a string attribute (variable or fixed length); throws when missing or not a string.
  std::string attr_string(const std::string& key) const;
  // Reads an integer scalar attribute as int64; throws when missing or not an integer.
  std::int64_t attr_int64(const std::string& key) const;
  // Reads a numeric scalar attribute as double; throws when missing or not numeric.
  double attr_double(const std::string& key) const;
  // Deletes an attribute; no-op when missing.
  void remove_attr(const std::string& key);

  // Sets the commit marker attribute "complete" = 1 (write it last).
  void mark_complete() { set_attr(kCompleteAttr, std::int64_t{1}); }
  // True when the commit marker is present and equal to 1.
  bool is_complete() const;
  // Name of the commit marker attribute.
  static constexpr const char* kCompleteAttr = "complete";

  // The raw identifier (for callers that need an HDF5 call not wrapped here).
  std::int64_t id() const { return handle_.id(); }

 protected:
  Hdf5Object() = default;
  Hdf5Object(Handle h, std::string file, std::string path)
      : handle_(std::move(h)), file_(std::move(file)), path_(std::move(path)) {}
  // "file: path: " prefix for messages about this object.
  std::string where() const;
  // "file: path/child: " prefix for messages about a child.
  std::string where(const std::string& child) const;
  // Absolute path of a child given relative to this object (or absolute).
  std::string child_path(const std::string& rel) const;

  Handle handle_;
  std::string file_;
  std::string path_;
};

// An N-d dataset of one of the DType element types.
class Hdf5Dataset : public Hdf5Object {
 public:
  // Current shape (empty for a scalar).
  std::vector<std::int64_t> shape() const;
  // Rank (number of dimensions).
  std::size_t rank() const { return shape().size(); }
  // Stored element type; throws when it is none of DType.
  DType dtype() const;

  // Reads the whole dataset; throws unless the stored dtype is exactly dtype_of<T>().
  template <class T>
  Array<T> read() const {
    Array<T> out;
    out.shape = shape();
    check_stored(out.shape, sizeof(T));
    out.data.resize(element_count(out.shape));
    read_raw(dtype_of<T>(), out.data.data(), out.data.size());
    return out;
  }
  // Reads rows [row0, row0 + n_rows) along the first dimension; throws on dtype mismatch or out of range.
  template <class T>
  Array<T> read_rows(std::int64_t row0, std::int64_t n_rows) const {
    Array<T> out;
    out.shape = shape();
    check_rows(out.shape, row0, n_rows);
    check_stored(out.shape, sizeof(T));
    out.shape[0] = n_rows;
    out.data.resize(element_count(out.shape));
    read_rows_raw(dtype_of<T>(), row0, n_rows, out.data.data());
    return out;
  }
  // Appends rows (shape [k, d1, ...] with d1.. equal to the stored ones) to an extendable dataset.
  template <class T>
  void append(const T* data, const std::vector<std::int64_t>& rows_shape) {
    append_raw(dtype_of<T>(), data, rows_shape);
  }

  // Product of a shape's extents (1 for a scalar); throws Hdf5Error when it overflows.
  static std::size_t element_count(const std::vector<std::int64_t>& shape);
  // Bytes stored in the file for this dataset (H5Dget_storage_size).
  std::uint64_t storage_bytes() const;

 private:
  friend class Hdf5Group;
  using Hdf5Object::Hdf5Object;
  void read_raw(DType want, void* out, std::size_t n) const;
  void read_rows_raw(DType want, std::int64_t row0, std::int64_t n_rows, void* out) const;
  void check_rows(const std::vector<std::int64_t>& shape, std::int64_t row0, std::int64_t n_rows) const;
  // Before a read allocates: the shape's byte count must not overflow and must be backed by
  // stored data (at most ~1000x its stored bytes, deflate's limit): a chunked dataset can
  // declare any extent in a file of a few KB, and reading it would allocate all of it.
  void check_stored(const std::vector<std::int64_t>& shape, std::size_t element_size) const;
  void append_raw(DType dt, const void* data, const std::vector<std::int64_t>& rows_shape);
};

// A group: children addressed by relative ("a/b") or absolute ("/a/b") paths.
class Hdf5Group : public Hdf5Object {
 public:
  // True when a link of that path exists (every intermediate group too).
  bool exists(const std::string& path) const;
  // True when the path exists and is a group.
  bool has_group(const std::string& path) const;
  // True when the path exists and is a dataset.
  bool has_dataset(const std::string& path) const;

  // Creates a group, creating missing intermediate groups; throws if it exists.
  Hdf5Group create_group(const std::string& path);
  // Opens an existing group; throws naming the path when missing or not a group.
  Hdf5Group open_group(const std::string& path) const;
  // Opens the group, creating it (and intermediates) when missing.
  Hdf5Group require_group(const std::string& path);
  // Names of the direct child groups, sorted by name.
  std::vector<std::string> list_groups() const;
  // Names of the direct child datasets, sorted by name.
  std::vector<std::string> list_datasets() const;
  // Names of every direct child link, sorted, including links whose object no
  // longer opens (what a killed writer can leave); list_groups skips those.
  std::vector<std::string> list_links() const;
  // Renames a link (H5Lmove, one metadata change); throws when from is missing or to exists.
  void move(const std::string& from, const std::string& to);
  // Deletes the link of a child (group or dataset); throws when missing. Space is not reclaimed.
  void remove(const std::string& path);

  // Writes a new dataset from prod(shape) row-major elements; throws if it exists.
  template <class T>
  Hdf5Dataset write(const std::string& path, const T* data, const std::vector<std::int64_t>& shape,
                    const DatasetOptions& options = {}) {
    return write_raw(path, dtype_of<T>(), data, shape, options);
  }
  // Writes a new dataset from a vector whose size must equal prod(shape).
  template <class T>
  Hdf5Dataset write(const std::string& path, const std::vector<T>& data,
                    const std::vector<std::int64_t>& shape, const DatasetOptions& options = {}) {
    check_size(path, data.size(), shape);
    return write_raw(path, dtype_of<T>(), data.data(), shape, options);
  }
  // Writes a 1-d dataset from a vector.
  template <class T>
  Hdf5Dataset write(const std::string& path, const std::vector<T>& data) {
    return write_raw(path, dtype_of<T>(), data.data(), {static_cast<std::int64_t>(data.size())}, {});
  }
  // Opens an existing dataset; throws naming the path when missing or not a dataset.
  Hdf5Dataset open_dataset(const std::string& path) const;
  // Opens a dataset and checks its dtype and rank (rank < 0: any); throws naming what differs.
  Hdf5Dataset open_dataset(const std::string& path, DType dtype, int rank) const;
  // Reads a whole dataset as T (exact dtype match required).
  template <class T>
  Array<T> read(const std::string& path) const {
    return open_dataset(path).read<T>();
  }

 protected:
  friend class Hdf5File;
  using Hdf5Object::Hdf5Object;
  Hdf5Dataset write_raw(const std::string& path, DType dt, const void* data,
                        const std::vector<std::int64_t>& shape, const DatasetOptions& options);
  void check_size(const std::string& path, std::size_t n, const std::vector<std::int64_t>& shape) const;
  std::vector<std::string> list_children(bool groups) const;
};

// An open HDF5 file; it is also its root group "/".
class Hdf5File : public Hdf5Group {
 public:
  // Not open.
  Hdf5File() = default;
  // Opens or creates a file; throws Hdf5Error naming the file and the reason.
  static Hdf5File open(const std::string& filename, FileMode mode);
  // True when open.
  bool is_open() const { return handle_.valid(); }
  // True when opened for writing.
  bool writable() const { return writable_; }
  // Writes every buffered change to disk (H5Fflush, global scope).
  void flush();
  // Flushes and closes (idempotent); the destructor does the same but cannot report errors.
  void close();
  ~Hdf5File();
  Hdf5File(Hdf5File&&) noexcept = default;
  Hdf5File& operator=(Hdf5File&& o) noexcept;

 private:
  Hdf5File(Handle h, std::string file, bool writable)
      : Hdf5Group(std::move(h), std::move(file), "/"), writable_(writable) {}
  bool writable_ = false;
};

}  // namespace guard::io
