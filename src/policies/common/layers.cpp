#include "policies/common/layers.h"

#include <cmath>
#include <limits>
#include <map>
#include <sstream>

namespace guard {
namespace common {

namespace {
torch::nn::Linear linear(std::int64_t in, std::int64_t out, bool bias) {
  return torch::nn::Linear(torch::nn::LinearOptions(in, out).bias(bias));
}
bool ends_with(const std::string& s, const std::string& suffix) {
  return s.size() >= suffix.size() && s.compare(s.size() - suffix.size(), suffix.size(), suffix) == 0;
}
}  // namespace

RmsNormImpl::RmsNormImpl(std::int64_t dim, double eps_, bool unit_offset_) : eps(eps_), unit_offset(unit_offset_) {
  weight = register_parameter("weight", unit_offset_ ? torch::zeros({dim}) : torch::ones({dim}));
}

torch::Tensor RmsNormImpl::forward(const torch::Tensor& x) {
  auto xf = x.to(torch::kFloat);
  auto normed = xf * torch::rsqrt(xf.pow(2).mean(-1, /*keepdim=*/true) + eps);
  return normed * (unit_offset ? weight + 1.0 : weight);
}

GatedMlpImpl::GatedMlpImpl(std::int64_t width, std::int64_t hidden, Activation act_) : act(act_) {
  gate_proj = register_module("gate_proj", linear(width, hidden, false));
  up_proj = register_module("up_proj", linear(width, hidden, false));
  down_proj = register_module("down_proj", linear(hidden, width, false));
}

torch::Tensor GatedMlpImpl::forward(const torch::Tensor& x) {
  auto g = gate_proj(x);
  g = act == Activation::kSilu ? torch::silu(g) : torch::gelu(g, "tanh");
  return down_proj(g * up_proj(x));
}

AttnProjImpl::AttnProjImpl(std::int64_t width, std::int64_t n_heads, std::int64_t n_kv_heads, std::int64_t head_dim,
                           std::int64_t kv_in) {
  q_proj = register_module("q_proj", linear(width, n_heads * head_dim, false));
  k_proj = register_module("k_proj", linear(kv_in, n_kv_heads * head_dim, false));
  v_proj = register_module("v_proj", linear(kv_in, n_kv_heads * head_dim, false));
  o_proj = register_module("o_proj", linear(n_heads * head_dim, width, false));
}

DecoderLayerImpl::DecoderLayerImpl(const DecoderShape& s) {
  self_attn = register_module("self_attn", AttnProj(s.width, s.n_heads, s.n_kv_heads, s.head_dim, s.kv_in > 0 ? s.kv_in : s.width));
  mlp = register_module("mlp", GatedMlp(s.width, s.mlp_dim, s.act));
  input_layernorm = register_module("input_layernorm", RmsNorm(s.width, s.eps, s.unit_offset_norm));
  post_attention_layernorm = register_module("post_attention_layernorm", RmsNorm(s.width, s.eps, s.unit_offset_norm));
}

DecoderStackImpl::DecoderStackImpl(const DecoderShape& s, std::int64_t n_layers) {
  layers = register_module("layers", torch::nn::ModuleList());
  for (std::int64_t i = 0; i < n_layers; ++i) {
    auto l = DecoderLayer(s);
    layers->push_back(l);
    typed.push_back(l);
  }
  norm = register_module("norm", RmsNorm(s.width, s.eps, s.unit_offset_norm));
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
  auto qg = q.to(torch::kFloat).reshape({B, Hkv, G * S, D});
  auto scores = torch::matmul(qg, k.to(torch::kFloat).transpose(2, 3)) * (1.0 / std::sqrt(static_cast<double>(D)));
  if (mask.defined()) {
    auto m = mask.unsqueeze(0).expand({G, S, N}).reshape({G * S, N});  // (G*S, N)
    scores = scores.masked_fill(m.logical_not(), std::numeric_limits<float>::lowest());
  }
  auto p = torch::softmax(scores, -1);                 // (B, Hkv, G*S, N)
  auto out = torch::matmul(p, v.to(torch::kFloat));   // (B, Hkv, G*S, D)
  if (probs) *probs = p.reshape({B, Hq, S, N});
  return out.reshape({B, Hq, S, D}).transpose(1, 2).reshape({B, S, Hq * D});
}

std::pair<torch::Tensor, torch::Tensor> rope_tables(const torch::Tensor& positions, std::int64_t head_dim, double base) {
  const auto half = head_dim / 2;
  auto exponents = torch::arange(half, torch::kFloat) * (2.0f / static_cast<float>(head_dim));
  auto timescale = torch::pow(torch::tensor(static_cast<float>(base)), exponents);  // (D/2)
  auto radians = positions.to(torch::kFloat).unsqueeze(-1) / timescale;             // (S, D/2)
  return {torch::cos(radians), torch::sin(radians)};
}

torch::Tensor rope_apply(const torch::Tensor& x, const torch::Tensor& cos, const torch::Tensor& sin) {
  const auto half = x.size(-1) / 2;
  auto xf = x.to(torch::kFloat);
  auto x1 = xf.narrow(-1, 0, half);
  auto x2 = xf.narrow(-1, half, half);
  return torch::cat({x1 * cos - x2 * sin, x2 * cos + x1 * sin}, -1);
}

torch::Tensor valid_position_ids(const std::vector<TokenKind>& kinds) {
  std::vector<std::int64_t> pos(kinds.size());
  std::int64_t c = 0;
  for (std::size_t i = 0; i < kinds.size(); ++i) {
    c += kinds[i] != TokenKind::kPadding;
    pos[i] = c - 1;
  }
  return torch::tensor(pos, torch::kLong);
}

PrefixPass prefix_pass(std::vector<DecoderLayer>& layers, RmsNorm& norm, torch::Tensor h, const torch::Tensor& mask,
                       double rope_base, std::int64_t n_heads, std::int64_t n_kv_heads, std::int64_t head_dim,
                       const std::vector<TokenKind>& kinds) {
  const auto rope = rope_tables(valid_position_ids(kinds), head_dim, rope_base);
  PrefixPass out;
  out.cache.kinds = kinds;
  for (auto& layer : layers) {
    auto& a = layer->self_attn;
    auto x = layer->input_layernorm(h);
    auto q = rope_apply(split_heads(a->q_proj(x), n_heads, head_dim), rope.first, rope.second);
    auto k = rope_apply(split_heads(a->k_proj(x), n_kv_heads, head_dim), rope.first, rope.second);  // post-RoPE
    auto v = split_heads(a->v_proj(x), n_kv_heads, head_dim);
    out.cache.keys.push_back(k);
    out.cache.values.push_back(v);
    h = h + a->o_proj(gqa_attention(q, k, v, mask, nullptr));
    h = h + layer->mlp(layer->post_attention_layernorm(h));
  }
  out.hidden = norm(h);
  const auto N = static_cast<std::int64_t>(kinds.size());
  std::vector<float> w(N);
  for (std::int64_t i = 0; i < N; ++i) w[i] = kinds[i] != TokenKind::kPadding;
  auto wt = torch::tensor(w).view({1, N, 1});
  out.pooled = (out.hidden * wt).sum(1) / wt.sum().clamp_min(1.0);
  return out;
}

torch::Tensor time_embedding(const torch::Tensor& t, std::int64_t width, double min_period, double max_period) {
  auto frac = torch::linspace(0.0, 1.0, width / 2, torch::kDouble);
  auto period = min_period * torch::pow(torch::tensor(max_period / min_period, torch::kDouble), frac);
  auto scale = (2.0 * M_PI) / period;                                 // (W/2)
  auto arg = scale.unsqueeze(0) * t.to(torch::kDouble).unsqueeze(1);  // (B, W/2)
  return torch::cat({torch::sin(arg), torch::cos(arg)}, 1).to(torch::kFloat);  // (B, W)
}

namespace {

torch::nn::LayerNorm layer_norm(std::int64_t w, double eps) {
  return torch::nn::LayerNorm(torch::nn::LayerNormOptions({w}).eps(eps));
}

// Holders that give the SigLIP parameters their HF names.
struct SiglipAttnImpl : torch::nn::Module {
  explicit SiglipAttnImpl(std::int64_t w) {
    q_proj = register_module("q_proj", linear(w, w, true));
    k_proj = register_module("k_proj", linear(w, w, true));
    v_proj = register_module("v_proj", linear(w, w, true));
    out_proj = register_module("out_proj", linear(w, w, true));
  }
  torch::nn::Linear q_proj{nullptr}, k_proj{nullptr}, v_proj{nullptr}, out_proj{nullptr};
};
TORCH_MODULE(SiglipAttn);

struct SiglipMlpImpl : torch::nn::Module {
  SiglipMlpImpl(std::int64_t w, std::int64_t h) {
    fc1 = register_module("fc1", linear(w, h, true));
    fc2 = register_module("fc2", linear(h, w, true));
  }
  torch::nn::Linear fc1{nullptr}, fc2{nullptr};
};
TORCH_MODULE(SiglipMlp);

struct SiglipLayerImpl : torch::nn::Module {
  explicit SiglipLayerImpl(const SiglipShape& s) {
    layer_norm1 = register_module("layer_norm1", layer_norm(s.width, s.layer_norm_eps));
    self_attn = register_module("self_attn", SiglipAttn(s.width));
    layer_norm2 = register_module("layer_norm2", layer_norm(s.width, s.layer_norm_eps));
    mlp = register_module("mlp", SiglipMlp(s.width, s.mlp_dim));
  }
  torch::nn::LayerNorm layer_norm1{nullptr}, layer_norm2{nullptr};
  SiglipAttn self_attn{nullptr};
  SiglipMlp mlp{nullptr};
};
TORCH_MODULE(SiglipLayer);

struct SiglipEmbeddingsImpl : torch::nn::Module {
  explicit SiglipEmbeddingsImpl(const SiglipShape& s) {
    patch_embedding = register_module(
        "patch_embedding", torch::nn::Conv2d(torch::nn::Conv2dOptions(3, s.width, s.patch_size).stride(s.patch_size)));
    position_embedding = register_module("position_embedding", torch::nn::Embedding(s.n_patches(), s.width));
  }
  torch::nn::Conv2d patch_embedding{nullptr};
  torch::nn::Embedding position_embedding{nullptr};
};
TORCH_MODULE(SiglipEmbeddings);

struct SiglipEncoderImpl : torch::nn::Module {
  explicit SiglipEncoderImpl(const SiglipShape& s) {
    layers = register_module("layers", torch::nn::ModuleList());
    for (std::int64_t i = 0; i < s.n_layers; ++i) {
      auto l = SiglipLayer(s);
      layers->push_back(l);
      typed.push_back(l);
    }
  }
  torch::nn::ModuleList layers{nullptr};
  std::vector<SiglipLayer> typed;
};
TORCH_MODULE(SiglipEncoder);

}  // namespace

SiglipVisionImpl::SiglipVisionImpl(const SiglipShape& s) : shape(s) {
  auto emb = register_module("embeddings", SiglipEmbeddings(s));
  patch_embedding = emb->patch_embedding;
  position_embedding = emb->position_embedding;
  auto enc = register_module("encoder", SiglipEncoder(s));
  for (auto& l : enc->typed) {
    Block b;
    b.layer_norm1 = l->layer_norm1;
    b.layer_norm2 = l->layer_norm2;
    b.q_proj = l->self_attn->q_proj;
    b.k_proj = l->self_attn->k_proj;
    b.v_proj = l->self_attn->v_proj;
    b.out_proj = l->self_attn->out_proj;
    b.fc1 = l->mlp->fc1;
    b.fc2 = l->mlp->fc2;
    blocks.push_back(b);
  }
  post_layernorm = register_module("post_layernorm", layer_norm(s.width, s.layer_norm_eps));
}

torch::Tensor SiglipVisionImpl::forward(const torch::Tensor& images) {
  const auto hd = shape.width / shape.n_heads;
  auto x = patch_embedding(images.to(torch::kFloat)).flatten(2).transpose(1, 2);  // (B, P, Dv)
  x = x + position_embedding->weight.unsqueeze(0);
  for (auto& b : blocks) {
    auto h = b.layer_norm1(x);
    auto q = split_heads(b.q_proj(h), shape.n_heads, hd);
    auto k = split_heads(b.k_proj(h), shape.n_heads, hd);
    auto v = split_heads(b.v_proj(h), shape.n_heads, hd);
    x = x + b.out_proj(gqa_attention(q, k, v, torch::Tensor(), nullptr));
    x = x + b.fc2(torch::gelu(b.fc1(b.layer_norm2(x)), "tanh"));
  }
  return post_layernorm(x);
}

void init_uniform(torch::nn::Module& module, at::Generator& gen, double norm_weight, double norm_jitter) {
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
      const double centre = ends_with(name, "bias") ? 0.0 : norm_weight;
      if (norm_jitter > 0)
        t.copy_(centre + (torch::rand(t.sizes(), gen, torch::kFloat) * 2.0 - 1.0) * norm_jitter);
      else
        t.fill_(centre);
      continue;
    }
    const double bound = 1.0 / std::sqrt(static_cast<double>(fan_in));
    t.copy_(torch::rand(t.sizes(), gen, torch::kFloat) * (2.0 * bound) - bound);
  }
}

void set_requires_grad(torch::nn::Module& module, bool value) {
  for (auto& p : module.parameters(/*recurse=*/true)) p.set_requires_grad(value);
}

std::string shape_str(at::IntArrayRef sizes) {
  std::ostringstream os;
  os << "[";
  for (std::size_t i = 0; i < sizes.size(); ++i) os << (i ? ", " : "") << sizes[i];
  os << "]";
  return os.str();
}

}  // namespace common
}  // namespace guard
