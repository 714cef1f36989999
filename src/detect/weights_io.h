// Private F32 safetensors writer/reader for detector weights (torch-free format:
// u64 little-endian header length, JSON header {name: {dtype, shape, data_offsets}},
// raw little-endian data). To be replaced by guard/io/safetensors.h when it lands.
#pragma once

#include <cstdint>
#include <map>
#include <string>
#include <vector>

namespace guard::detail {

// One F32 tensor: its shape and row-major values.
struct F32Tensor {
  std::vector<int64_t> shape;  // (d0, d1, ...)
  std::vector<float> data;     // prod(shape) values
};

// Writes tensors (sorted by name) with optional string metadata; throws naming the file.
void write_safetensors_f32(const std::string& path, const std::map<std::string, F32Tensor>& tensors,
                           const std::map<std::string, std::string>& metadata = {});

// Reads every tensor (F32 only); throws naming the file and tensor on any inconsistency.
std::map<std::string, F32Tensor> read_safetensors_f32(const std::string& path);

}  // namespace guard::detail
