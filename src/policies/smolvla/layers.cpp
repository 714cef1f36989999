#include "policies/smolvla/layers.h"

#include <limits>
#include <map>

namespace guard {
namespace smolvla {
namespace detail {

RmsNormImpl::RmsNormImpl(std::int64_t dim, double eps_) : eps(eps_) {
  weight = register_parameter("weight", torch::ones({dim}));
}

torch::Tensor RmsNormImpl::forward(const torch::Tensor& x) {
  auto var = x.pow(2).mean(-1, /*keepdim=*/true);
  return weight * (x * torch::rsqrt(var + eps));
}

namespace {
torch::nn::Linear linear(std::int64_t in, std::int64_t out, bool bias = false) {
  return torch::nn::Linear(torch::nn::LinearOptions(in, out).bias(bias));
}
}  // namespace

LlamaMlpImpl::LlamaMlpImpl(std::int64_t width, std::int64_t hidden) {
  gate_proj = register_module("gate_proj", linear(width, hidden));
  up_proj = register_module("up_proj", linear(width, hidden));
  down_proj = register_module("down_proj", linear(hidden, width));
}

torch::Tensor LlamaMlpImpl::forward(const torch::Tensor& x) {
  return down_proj(torch::silu(gate_proj(x)) * up_proj(x));
}

LlamaAttnImpl::LlamaAttnImpl(std::int64_t width, std::int64_t n_heads, std::int64_t n_kv_heads,
                             std::int64_t head_dim, std::int64_t kv_in) {
  q_proj = register_module("q_proj", linear(width, n_heads * head_dim));
  k_proj = register_module("k_proj", linear(kv_in, n_kv_heads * head_dim));
  v_proj = register_module("v_proj", linear(kv_in, n_kv_heads * head_dim));
  o_proj = register_module("o_proj", linear(n_heads * head_dim, width));
}

LlamaLayerImpl::LlamaLayerImpl(std::int64_t width, std::int64_t n_heads, std::int64_t n_kv_heads,
                               std::int64_t head_dim, std::int64_t kv_in, std::int64_t mlp_dim, double eps) {
  self_attn = register_module("self_attn", LlamaAttn(width, n_heads, n_kv_heads, head_dim, kv_in));
  mlp = register_module("mlp", LlamaMlp(width, mlp_dim));
  input_layernorm = register_module("input_layernorm", RmsNorm(width, eps));
  post_attention_layernorm = register_module("post_attention_layernorm", RmsNorm(width, eps));
}

torch::Tensor split_heads(const torch::Tensor& x, std::int64_t heads, std::int64_t head_dim) {
  return x.view({x.size(0), x.size(1), heads, head_dim}).transpose(1, 2);
}

torch::Tensor gqa_attention(const torch::Tensor& q, const torch::Tensor& k, const torch::Tensor& v,
                            const torch::Tensor& mask, torch::Tensor* probs) {
  const auto B = q.size(0), Hq = q.size(1), S = q.size(2), D = q.size(3);
  const auto Hkv = k.size(1), N = k.size(2);
  const auto G = Hq / Hkv;
  // Group the G query heads of each KV head along the query axis: (B, Hkv, G*S, D).
  auto qg = q.reshape({B, Hkv, G * S, D});
  auto scores = torch::matmul(qg, k.transpose(2, 3)) * (1.0 / std::sqrt(static_cast<double>(D)));  // (B, Hkv, G*S, N)
  if (mask.defined()) {
    auto m = mask.unsqueeze(0).expand({G, S, N}).reshape({G * S, N});  // (G*S, N)
    scores = scores.masked_fill(m.logical_not(), std::numeric_limits<float>::lowest());
  }
  auto p = torch::softmax(scores, -1);
  auto out = torch::matmul(p, v);  // (B, Hkv, G*S, D)
  if (probs) *probs = p.reshape({B, Hq, S, N});
  return out.reshape({B, Hq, S, D}).transpose(1, 2).reshape({B, S, Hq * D});
}

std::pair<torch::Tensor, torch::Tensor> rope_tables(const torch::Tensor& positions, std::int64_t head_dim,
                                                    double base) {
  const auto half = head_dim / 2;
  auto exponents = torch::arange(half, torch::kFloat) * (2.0f / static_cast<float>(head_dim));
  auto timescale = torch::pow(torch::tensor(static_cast<float>(base)), exponents);  // (D/2)
  auto radians = positions.to(torch::kFloat).unsqueeze(-1) / timescale;             // (S, D/2)
  return {torch::cos(radians), torch::sin(radians)};
}

torch::Tensor rope_apply(const torch::Tensor& x, const torch::Tensor& cos, const torch::Tensor& sin) {
  const auto half = x.size(-1) / 2;
  auto x1 = x.narrow(-1, 0, half);
  auto x2 = x.narrow(-1, half, half);
  return torch::cat({x1 * cos - x2 * sin, x2 * cos + x1 * sin}, -1);
}

namespace {
bool ends_with(const std::string& s, const std::string& suffix) {
  return s.size() >= suffix.size() && s.compare(s.size() - suffix.size(), suffix.size(), suffix) == 0;
}
}  // namespace

void init_uniform(torch::nn::Module& module, at::Generator& gen) {
  torch::NoGradGuard no_grad;
  auto params = module.named_parameters(/*recurse=*/true);
  std::map<std::string, torch::Tensor> by_name;
  for (const auto& p : params) by_name[p.key()] = p.value();
  for (const auto& p : params) {
    const std::string& name = p.key();
    torch::Tensor t = p.value();
    std::int64_t fan_in = 0;
    if (t.dim() >= 2) {
      fan_in = t.numel() / t.size(0);
    } else if (ends_with(name, "bias")) {
      auto w = by_name.find(name.substr(0, name.size() - 4) + "weight");
      if (w != by_name.end() && w->second.dim() >= 2) fan_in = w->second.numel() / w->second.size(0);
    }
    if (fan_in == 0) {
      // A 1-D weight is a norm scale (1); a bias next to it is a norm shift (0).
      if (ends_with(name, "bias")) t.zero_(); else t.fill_(1.0);
      continue;
    }
    const double bound = 1.0 / std::sqrt(static_cast<double>(fan_in));
    t.copy_(torch::rand(t.sizes(), gen, torch::kFloat) * (2.0 * bound) - bound);
  }
}

void set_requires_grad(torch::nn::Module& module, bool value) {
  for (auto& p : module.parameters(/*recurse=*/true)) p.set_requires_grad(value);
}

}  // namespace detail
}  // namespace smolvla
}  // namespace guard
