// Conversions between the torch-free safetensors tensors of guard/io and
// libtorch tensors (float32, CPU, contiguous).
#pragma once

#include <ATen/core/Tensor.h>

#include <map>
#include <string>

#include "guard/io/safetensors.h"

namespace guard {

// A float32 CPU tensor with the shape and values of t (copied).
at::Tensor to_tensor(const io::StTensor& t);
// The values of a tensor, to be stored as `dtype` (F32, F16, BF16 or I64).
io::StTensor from_tensor(const at::Tensor& t, const std::string& dtype = "F32");
// Every tensor of a file as float32 torch tensors.
std::map<std::string, at::Tensor> to_tensors(const io::Safetensors& st);

}  // namespace guard
