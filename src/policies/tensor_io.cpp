#include "guard/policies/tensor_io.h"

#include <torch/torch.h>

namespace guard {

at::Tensor to_tensor(const io::StTensor& t) {
  auto out = torch::empty(t.shape, torch::kFloat);
  if (!t.data.empty()) std::memcpy(out.data_ptr<float>(), t.data.data(), t.data.size() * sizeof(float));
  return out;
}

io::StTensor from_tensor(const at::Tensor& t, const std::string& dtype) {
  io::StTensor out;
  out.dtype = dtype;
  out.shape = t.sizes().vec();
  auto c = t.detach().to(torch::kCPU, torch::kFloat).contiguous();
  out.data.assign(c.data_ptr<float>(), c.data_ptr<float>() + c.numel());
  return out;
}

std::map<std::string, at::Tensor> to_tensors(const io::Safetensors& st) {
  std::map<std::string, at::Tensor> out;
  for (const auto& kv : st.tensors) out.emplace(kv.first, to_tensor(kv.second));
  return out;
}

}  // namespace guard
