// libtorch helpers private to the baselines: small MLPs, tensor <-> safetensors
// conversion of module parameters, and row-major float buffers as tensors.
#pragma once

#include <torch/torch.h>

#include <map>
#include <memory>
#include <string>
#include <vector>

#include "guard/io/safetensors.h"

namespace guard::baselines::detail {

// Hidden-layer activation of an MLP.
enum class Act { kReLU, kSiLU };

// A Sequential MLP in -> hidden... -> out (no activation after the last layer).
struct MlpBox {
  torch::nn::Sequential net;
  int in = 0, out = 0;
  std::vector<int> hidden;
  Act act = Act::kReLU;
};

// Builds an MLP (default PyTorch init; parameters drawn from the global generator).
std::shared_ptr<MlpBox> make_mlp(int in, const std::vector<int>& hidden, int out, Act act);

// A (n, d) float32 tensor copying v (n*d values).
torch::Tensor rows_tensor(const std::vector<float>& v, int64_t n, int64_t d);

// Stores every parameter and buffer of m as "<prefix>.<name>" (float32).
void put_module(const torch::nn::Module& m, const std::string& prefix, std::map<std::string, io::StTensor>& arrays);
// Copies "<prefix>.<name>" tensors into m; throws naming `where` and the tensor when missing or mis-shaped.
void get_module(torch::nn::Module& m, const std::string& prefix, const io::Safetensors& arrays, const std::string& where);

// A float vector as a safetensors tensor of the given shape.
io::StTensor st_tensor(std::vector<float> data, std::vector<int64_t> shape);
// A double vector as a float32 safetensors tensor.
io::StTensor st_tensor_d(const std::vector<double>& data, std::vector<int64_t> shape);
// The tensor `name` (throws naming `where` when absent).
const io::StTensor& st_get(const io::Safetensors& a, const std::string& name, const std::string& where);
// Tensor data as doubles.
std::vector<double> st_doubles(const io::StTensor& t);

// Runs f with autograd off and a fixed single-threaded-safe guard (no grad mode).
template <class F>
auto no_grad(F f) {
  torch::NoGradGuard g;
  return f();
}

}  // namespace guard::baselines::detail
