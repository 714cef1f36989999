// libtorch helpers private to the baselines.
#include "torch_util.h"

#include <stdexcept>

namespace guard::baselines::detail {

std::shared_ptr<MlpBox> make_mlp(int in, const std::vector<int>& hidden, int out, Act act) {
  auto box = std::make_shared<MlpBox>();
  box->in = in;
  box->out = out;
  box->hidden = hidden;
  box->act = act;
  int prev = in;
  for (int h : hidden) {
    box->net->push_back(torch::nn::Linear(prev, h));
    if (act == Act::kReLU) box->net->push_back(torch::nn::ReLU());
    else box->net->push_back(torch::nn::SiLU());
    prev = h;
  }
  box->net->push_back(torch::nn::Linear(prev, out));
  return box;
}

torch::Tensor rows_tensor(const std::vector<float>& v, int64_t n, int64_t d) {
  if (static_cast<int64_t>(v.size()) != n * d)
    throw std::invalid_argument("rows_tensor: " + std::to_string(v.size()) + " values, expected " + std::to_string(n * d));
  return torch::from_blob(const_cast<float*>(v.data()), {n, d}, torch::kFloat32).clone();
}

void put_module(const torch::nn::Module& m, const std::string& prefix, std::map<std::string, io::StTensor>& arrays) {
  auto put = [&](const std::string& name, const torch::Tensor& t0) {
    auto t = t0.detach().to(torch::kFloat32).contiguous();
    io::StTensor s;
    s.dtype = "F32";
    for (auto d : t.sizes()) s.shape.push_back(d);
    s.data.assign(t.data_ptr<float>(), t.data_ptr<float>() + t.numel());
    arrays[prefix + "." + name] = std::move(s);
  };
  for (const auto& p : m.named_parameters()) put(p.key(), p.value());
  for (const auto& b : m.named_buffers()) put(b.key(), b.value());
}

void get_module(torch::nn::Module& m, const std::string& prefix, const io::Safetensors& arrays, const std::string& where) {
  torch::NoGradGuard g;
  auto get = [&](const std::string& name, torch::Tensor t) {
    const auto& s = st_get(arrays, prefix + "." + name, where);
    std::vector<int64_t> shape(t.sizes().begin(), t.sizes().end());
    if (s.shape != shape)
      throw std::runtime_error(where + ": tensor \"" + prefix + "." + name + "\": shape mismatch with the configured network");
    t.copy_(torch::from_blob(const_cast<float*>(s.data.data()), t.sizes(), torch::kFloat32));
  };
  for (auto& p : m.named_parameters()) get(p.key(), p.value());
  for (auto& b : m.named_buffers()) get(b.key(), b.value());
}

io::StTensor st_tensor(std::vector<float> data, std::vector<int64_t> shape) {
  io::StTensor t;
  t.dtype = "F32";
  t.shape = std::move(shape);
  t.data = std::move(data);
  return t;
}

io::StTensor st_tensor_d(const std::vector<double>& data, std::vector<int64_t> shape) {
  return st_tensor(std::vector<float>(data.begin(), data.end()), std::move(shape));
}

const io::StTensor& st_get(const io::Safetensors& a, const std::string& name, const std::string& where) {
  auto it = a.tensors.find(name);
  if (it == a.tensors.end()) throw std::runtime_error(where + ": missing tensor \"" + name + "\"");
  return it->second;
}

std::vector<double> st_doubles(const io::StTensor& t) { return std::vector<double>(t.data.begin(), t.data.end()); }

}  // namespace guard::baselines::detail
