// A torch-free reader and writer of the safetensors format (Hugging Face):
//   [u64 little-endian header length N][N bytes of JSON header][data bytes]
// The header maps each tensor name to {"dtype", "shape", "data_offsets": [begin,
// end)} (offsets relative to the start of the data bytes) and may hold a
// "__metadata__" object of string -> string.
//
// Nothing in a file is trusted: the header length is checked against the file
// size, every entry's dtype, shape and offsets are validated (in range, sizes
// equal to product(shape) x dtype size without overflow, no two tensors
// overlapping), and every failure throws guard::io::SafetensorsError with one
// line naming the file, the tensor (or field) and what was expected.
//
// Tensors are held as plain float32 vectors with their shape: F32, F16, BF16
// and F64 convert to float32; the integer dtypes I64, I32, I16, I8, U8 and BOOL
// too (exact up to 2^24). The writer stores F32, F16, BF16 (round to nearest
// even) or I64 per tensor. Torch conversions live in guard/policies/tensor_io.h.
#pragma once

#include <cstdint>
#include <map>
#include <stdexcept>
#include <string>
#include <vector>

namespace guard::io {

// The one exception type of the safetensors reader/writer.
class SafetensorsError : public std::runtime_error {
 public:
  using std::runtime_error::runtime_error;
};

// One tensor: its stored dtype name ("F32", "BF16", ...), shape and values.
struct StTensor {
  std::string dtype = "F32";          // dtype in the file (read) or to write
  std::vector<std::int64_t> shape;    // row-major; {} is a scalar
  std::vector<float> data;            // (product(shape)) values as float32

  // product(shape) (1 for a scalar).
  std::int64_t numel() const;
};

// Header entry of one tensor, before any data is read.
struct StEntry {
  std::string dtype;                  // as written in the file
  std::vector<std::int64_t> shape;
  std::uint64_t begin = 0, end = 0;   // byte range within the data section
};

// A whole file: tensors by name (sorted) and the metadata map.
struct Safetensors {
  std::map<std::string, StTensor> tensors;
  std::map<std::string, std::string> metadata;

  // True when a tensor of that name exists.
  bool contains(const std::string& name) const { return tensors.count(name) != 0; }
  // The tensor `name`; throws SafetensorsError naming it when absent.
  const StTensor& at(const std::string& name) const;
};

// Size in bytes of one element of a dtype name; 0 when the dtype is unknown.
std::size_t st_dtype_size(const std::string& dtype);

// Reads and validates the header only (cheap: no tensor data is read).
// metadata_out may be null.
std::map<std::string, StEntry> read_safetensors_header(const std::string& path,
                                                       std::map<std::string, std::string>* metadata_out = nullptr);

// Reads the whole file, converting every tensor to float32.
Safetensors read_safetensors(const std::string& path);

// Parses an in-memory image of a file; `what` names it in error messages.
Safetensors parse_safetensors(const std::vector<std::uint8_t>& bytes, const std::string& what);

// Serialises tensors (each stored as its .dtype: F32, F16, BF16 or I64) and
// metadata into the bytes of a safetensors file. Throws on a shape/data size
// mismatch or an unsupported dtype, naming the tensor.
std::vector<std::uint8_t> serialize_safetensors(const std::map<std::string, StTensor>& tensors,
                                                const std::map<std::string, std::string>& metadata = {});

// Writes serialize_safetensors(...) to path (through a temporary file renamed
// into place, so a crash never leaves a half-written file under that name).
void write_safetensors(const std::string& path, const std::map<std::string, StTensor>& tensors,
                       const std::map<std::string, std::string>& metadata = {});

// float32 <-> bfloat16 / float16 bit patterns (round to nearest even).
std::uint16_t float_to_bf16(float x);
float bf16_to_float(std::uint16_t bits);
std::uint16_t float_to_f16(float x);
float f16_to_float(std::uint16_t bits);

}  // namespace guard::io
