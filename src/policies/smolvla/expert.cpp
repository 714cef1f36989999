#include "guard/policies/smolvla/expert.h"

#include <ATen/CPUGeneratorImpl.h>
#include <torch/torch.h>

#include <cmath>
#include <sstream>
#include <stdexcept>

#include "policies/smolvla/layers.h"

namespace guard {
namespace smolvla {

using detail::LlamaLayer;
using detail::RmsNorm;

// ExpertConfig: is_self_attn_layer(), problems() and validate() are in config.cpp (torch-free).

namespace {

const char* kExpertPrefix = "model.vlm_with_expert.lm_expert.";
const char* kSuffixPrefix = "model.";

// The expert's Llama layers and final norm (LeRobot's lm_expert).
struct ExpertStackImpl : torch::nn::Module {
  explicit ExpertStackImpl(const ExpertConfig& c) {
    layers = register_module("layers", torch::nn::ModuleList());
    const std::int64_t kv_width = c.n_kv_heads * c.head_dim;
    for (std::int64_t i = 0; i < c.n_layers; ++i) {
      // Cross-attention layers project the VLM cache (kv_width) instead of the expert hidden state.
      const std::int64_t kv_in = c.is_self_attn_layer(i) ? c.width : kv_width;
      auto layer = detail::llama_layer(c.width, c.n_heads, c.n_kv_heads, c.head_dim, kv_in, c.mlp_dim, c.rms_norm_eps);
      layers->push_back(layer);
      typed.push_back(layer);
    }
    norm = register_module("norm", detail::llama_norm(c.width, c.rms_norm_eps));
  }
  torch::nn::ModuleList layers{nullptr};
  std::vector<LlamaLayer> typed;
  RmsNorm norm{nullptr};
};
TORCH_MODULE(ExpertStack);

// The suffix embedding and output projections (LeRobot's model.* heads).
struct SuffixImpl : torch::nn::Module {
  explicit SuffixImpl(const ExpertConfig& c) {
    action_in_proj = register_module("action_in_proj", torch::nn::Linear(c.max_action_dim, c.width));
    action_out_proj = register_module("action_out_proj", torch::nn::Linear(c.width, c.max_action_dim));
    action_time_mlp_in = register_module("action_time_mlp_in", torch::nn::Linear(2 * c.width, c.width));
    action_time_mlp_out = register_module("action_time_mlp_out", torch::nn::Linear(c.width, c.width));
  }
  torch::nn::Linear action_in_proj{nullptr}, action_out_proj{nullptr}, action_time_mlp_in{nullptr},
      action_time_mlp_out{nullptr};
};
TORCH_MODULE(Suffix);

// Holder so that one torch module owns both parts.
struct ExpertRootImpl : torch::nn::Module {
  explicit ExpertRootImpl(const ExpertConfig& c) {
    lm_expert = register_module("lm_expert", ExpertStack(c));
    suffix = register_module("suffix", Suffix(c));
  }
  ExpertStack lm_expert{nullptr};
  Suffix suffix{nullptr};
};
TORCH_MODULE(ExpertRoot);

std::string shape_str(const at::Tensor& t) {
  std::ostringstream os;
  os << t.sizes();
  return os.str();
}

}  // namespace

struct ActionExpert::Impl {
  ExpertConfig config;
  ExpertRoot root{nullptr};
  torch::Tensor cross_cos, cross_sin;  // (H, D/2) RoPE tables at positions 0..H-1
};

ActionExpert::ActionExpert(const ExpertConfig& config, std::uint64_t seed) : impl_(std::make_unique<Impl>()) {
  config.validate();
  impl_->config = config;
  impl_->root = ExpertRoot(config);
  auto gen = at::detail::createCPUGenerator(seed);
  detail::init_uniform(*impl_->root, gen);
  detail::set_requires_grad(*impl_->root, false);
  auto pos = torch::arange(config.chunk_size, torch::kLong);
  std::tie(impl_->cross_cos, impl_->cross_sin) = detail::rope_tables(pos, config.head_dim, config.rope_base);
}

ActionExpert::~ActionExpert() = default;

std::int64_t ActionExpert::chunk_size() const { return impl_->config.chunk_size; }
std::int64_t ActionExpert::action_dim() const { return impl_->config.max_action_dim; }
std::int64_t ActionExpert::executed_action_dim() const {
  const auto a = impl_->config.executed_action_dim;
  return a > 0 ? a : impl_->config.max_action_dim;
}
const ExpertConfig& ActionExpert::config() const { return impl_->config; }
torch::nn::Module& ActionExpert::module() { return *impl_->root; }

std::vector<std::pair<std::string, at::Tensor>> ActionExpert::named_parameters() const {
  std::vector<std::pair<std::string, at::Tensor>> out;
  for (const auto& p : impl_->root->lm_expert->named_parameters(true)) out.emplace_back(kExpertPrefix + p.key(), p.value());
  for (const auto& p : impl_->root->suffix->named_parameters(true)) out.emplace_back(kSuffixPrefix + p.key(), p.value());
  return out;
}

std::vector<at::Tensor> ActionExpert::parameters() const {
  std::vector<at::Tensor> out;
  for (auto& p : named_parameters()) out.push_back(p.second);
  return out;
}

std::int64_t ActionExpert::parameter_count() const {
  std::int64_t n = 0;
  for (auto& p : named_parameters()) n += p.second.numel();
  return n;
}

void ActionExpert::set_trainable(bool trainable) { detail::set_requires_grad(*impl_->root, trainable); }

at::Tensor ActionExpert::time_embedding(const at::Tensor& t, std::int64_t width, double min_period,
                                        double max_period) {
  return common::time_embedding(t, width, min_period, max_period);
}

at::Tensor apply_rope(const at::Tensor& x, const at::Tensor& positions, double base) {
  auto tables = detail::rope_tables(positions, x.size(-1), base);
  return detail::rope_apply(x.to(torch::kFloat), tables.first, tables.second);
}

at::Tensor ActionExpert::velocity(const at::Tensor& x_t, const at::Tensor& t, const KVCache& cache,
                                  AttentionTap* tap) {
  return forward(x_t, t, cache, tap).velocity;
}

ExpertOutput ActionExpert::forward(const at::Tensor& x_t, const at::Tensor& t, const KVCache& cache,
                                   AttentionTap* tap) {
  const ExpertConfig& c = impl_->config;
  const std::int64_t H = c.chunk_size, A = c.max_action_dim, D = c.head_dim;
  // Structural checks (cheap; finite checks are the caller's business).
  if (x_t.dim() != 3 || x_t.size(1) != H || x_t.size(2) != A)
    throw std::invalid_argument("smolvla expert: x_t has shape " + shape_str(x_t) + ", expected [B, " +
                                std::to_string(H) + ", " + std::to_string(A) + "]");
  const std::int64_t B = x_t.size(0);
  if (t.dim() != 1 || t.size(0) != B)
    throw std::invalid_argument("smolvla expert: t has shape " + shape_str(t) + ", expected [" + std::to_string(B) + "]");
  if (cache.n_layers() != c.n_layers)
    throw std::invalid_argument("smolvla expert: cache has " + std::to_string(cache.n_layers()) + " layers, expected " +
                                std::to_string(c.n_layers));
  // A batch-1 cache is shared by every chunk of the batch (projected once, broadcast).
  const std::int64_t Bc = cache.n_layers() > 0 && cache.keys[0].defined() && cache.keys[0].dim() == 4 &&
                                  cache.keys[0].size(0) == 1 ? 1 : B;
  for (std::int64_t l = 0; l < c.n_layers; ++l) {
    const auto& k = cache.keys[l];
    const auto& v = cache.values[l];
    const bool ok = k.defined() && v.defined() && k.dim() == 4 && k.sizes() == v.sizes() && k.size(0) == Bc &&
                    k.size(1) == c.n_kv_heads && k.size(2) == cache.n_positions() && k.size(3) == D;
    if (!ok)
      throw std::invalid_argument("smolvla expert: cache keys/values[" + std::to_string(l) + "] have shape " +
                                  (k.defined() ? shape_str(k) : std::string("undefined")) + " / " +
                                  (v.defined() ? shape_str(v) : std::string("undefined")) + ", expected [" +
                                  std::to_string(B) + " or 1, " + std::to_string(c.n_kv_heads) + ", " +
                                  std::to_string(cache.n_positions()) + ", " + std::to_string(D) + "]");
  }
  const std::int64_t N = cache.n_positions();
  auto valid = cache.attend_mask();  // (N) bool
  const std::int64_t n_valid = valid.sum().item<std::int64_t>();
  if (n_valid == 0) throw std::invalid_argument("smolvla expert: every cache position is padding");

  // Masks: self layers see the valid prefix and the chunk causally; cross layers the valid prefix.
  auto causal = torch::ones({H, H}, torch::kBool).tril();                           // (H, H)
  auto prefix_mask = valid.unsqueeze(0).expand({H, N});                             // (H, N)
  auto self_mask = torch::cat({prefix_mask, causal}, 1);                            // (H, N+H)
  // Suffix RoPE positions continue after the valid prefix (LeRobot: prefix_offsets + cumsum - 1).
  auto self_pos = torch::arange(n_valid, n_valid + H, torch::kLong);
  auto self_tables = detail::rope_tables(self_pos, D, c.rope_base);

  // Suffix embedding: action_time_mlp_out(silu(action_time_mlp_in([action_in_proj(x_t), temb(t)]))).
  auto& sfx = impl_->root->suffix;
  auto a = sfx->action_in_proj(x_t.to(torch::kFloat));                                   // (B, H, W)
  auto temb = time_embedding(t, c.width, c.min_period, c.max_period).unsqueeze(1).expand({B, H, c.width});
  auto h = sfx->action_time_mlp_out(torch::silu(sfx->action_time_mlp_in(torch::cat({a, temb}, 2))));  // (B, H, W)

  // Index of the layer whose probabilities go to the tap.
  std::int64_t tap_layer = c.n_layers - 1;
  for (std::int64_t l = c.n_layers - 1; l >= 0; --l) {
    if (!c.is_self_attn_layer(l)) {
      tap_layer = l;
      break;
    }
  }

  auto& stack = impl_->root->lm_expert;
  const std::int64_t kv_width = c.n_kv_heads * D;
  for (std::int64_t l = 0; l < c.n_layers; ++l) {
    auto& layer = stack->typed[l];
    auto& attn = layer->self_attn;
    auto xn = layer->input_layernorm(h);                                                // (B, H, W)
    auto q = detail::split_heads(attn->q_proj(xn), c.n_heads, D);                      // (B, Hq, H, D)
    torch::Tensor probs;
    torch::Tensor* probs_out = (tap && l == tap_layer) ? &probs : nullptr;
    torch::Tensor att;                                                                  // (B, H, Hq*D)
    if (c.is_self_attn_layer(l)) {
      q = detail::rope_apply(q, self_tables.first, self_tables.second);
      auto k = detail::rope_apply(detail::split_heads(attn->k_proj(xn), c.n_kv_heads, D), self_tables.first,
                                  self_tables.second);                                  // (B, Hkv, H, D)
      auto v = detail::split_heads(attn->v_proj(xn), c.n_kv_heads, D);                  // (B, Hkv, H, D)
      auto kk = torch::cat({cache.keys[l].expand({B, -1, -1, -1}), k}, 2);             // (B, Hkv, N+H, D)
      auto vv = torch::cat({cache.values[l].expand({B, -1, -1, -1}), v}, 2);
      att = detail::gqa_attention(q, kk, vv, self_mask, probs_out);
      if (probs_out) probs = probs.narrow(3, 0, N);
    } else {
      q = detail::rope_apply(q, impl_->cross_cos, impl_->cross_sin);
      // The cache's heads are concatenated (head-major) before the expert's k/v_proj.
      auto ck = cache.keys[l].transpose(1, 2).reshape({Bc, N, kv_width});             // (Bc, N, Hkv*D)
      auto cv = cache.values[l].transpose(1, 2).reshape({Bc, N, kv_width});
      auto k = detail::split_heads(attn->k_proj(ck), c.n_kv_heads, D).expand({B, -1, -1, -1});  // (B, Hkv, N, D)
      auto v = detail::split_heads(attn->v_proj(cv), c.n_kv_heads, D).expand({B, -1, -1, -1});
      att = detail::gqa_attention(q, k, v, prefix_mask, probs_out);
    }
    if (probs_out) tap->probs = probs;
    h = h + attn->o_proj(att);
    h = h + layer->mlp(layer->post_attention_layernorm(h));
  }
  ExpertOutput out;
  out.pre_velocity = stack->norm(h);                                                    // (B, H, W)
  out.velocity = sfx->action_out_proj(out.pre_velocity);                                // (B, H, A)
  return out;
}

}  // namespace smolvla
}  // namespace guard
