#include "guard/policies/pi0/expert.h"

#include <ATen/CPUGeneratorImpl.h>
#include <torch/torch.h>

#include <stdexcept>

#include "policies/common/layers.h"
#include "policies/pi0/keys.h"

namespace guard {
namespace pi0 {

using common::shape_str;

namespace {

struct HeadsImpl : torch::nn::Module {
  explicit HeadsImpl(const Pi0Config& c) {
    const auto W = c.expert.width;
    state_proj = register_module("state_proj", torch::nn::Linear(c.max_state_dim, W));
    action_in_proj = register_module("action_in_proj", torch::nn::Linear(c.max_action_dim, W));
    action_out_proj = register_module("action_out_proj", torch::nn::Linear(W, c.max_action_dim));
    action_time_mlp_in = register_module("action_time_mlp_in", torch::nn::Linear(2 * W, W));
    action_time_mlp_out = register_module("action_time_mlp_out", torch::nn::Linear(W, W));
  }
  torch::nn::Linear state_proj{nullptr}, action_in_proj{nullptr}, action_out_proj{nullptr},
      action_time_mlp_in{nullptr}, action_time_mlp_out{nullptr};
};
TORCH_MODULE(Heads);

struct ExpertRootImpl : torch::nn::Module {
  explicit ExpertRootImpl(const Pi0Config& c) {
    const auto& g = c.expert;
    common::DecoderShape s{g.width, g.n_heads, g.n_kv_heads, g.head_dim, g.mlp_dim, g.rms_norm_eps, true,
                           common::Activation::kGeluTanh, 0};
    stack = register_module("stack", common::DecoderStack(s, g.n_layers));
    heads = register_module("heads", Heads(c));
  }
  common::DecoderStack stack{nullptr};
  Heads heads{nullptr};
};
TORCH_MODULE(ExpertRoot);

}  // namespace

struct Pi0Expert::Impl {
  Pi0Config config;
  ExpertRoot root{nullptr};
};

Pi0Expert::Pi0Expert(const Pi0Config& config, std::uint64_t seed) : impl_(std::make_unique<Impl>()) {
  config.validate();
  impl_->config = config;
  impl_->root = ExpertRoot(config);
  auto gen = at::detail::createCPUGenerator(seed);
  common::init_uniform(*impl_->root->stack, gen, 0.0, 0.2);
  common::init_uniform(*impl_->root->heads, gen);
  common::set_requires_grad(*impl_->root, false);
}

Pi0Expert::~Pi0Expert() = default;

const Pi0Config& Pi0Expert::config() const { return impl_->config; }
torch::nn::Module& Pi0Expert::module() { return *impl_->root; }
void Pi0Expert::set_trainable(bool trainable) { common::set_requires_grad(*impl_->root, trainable); }

std::vector<std::pair<std::string, at::Tensor>> Pi0Expert::named_parameters() const {
  std::vector<std::pair<std::string, at::Tensor>> out;
  for (const auto& p : impl_->root->stack->named_parameters(true)) out.emplace_back(keys::kExpert + p.key(), p.value());
  for (const auto& p : impl_->root->heads->named_parameters(true)) out.emplace_back(keys::kHeads + p.key(), p.value());
  return out;
}

std::int64_t Pi0Expert::parameter_count() const {
  std::int64_t n = 0;
  for (auto& p : named_parameters()) n += p.second.numel();
  return n;
}

at::Tensor Pi0Expert::suffix_mask(const at::Tensor& valid, std::int64_t H) {
  const auto N = valid.size(0);
  auto prefix = valid.to(torch::kBool).unsqueeze(0).expand({H + 1, N});  // every suffix token sees the valid prefix
  auto suffix = torch::ones({H + 1, H + 1}, torch::kBool);
  suffix.index_put_({0, torch::indexing::Slice(1, torch::indexing::None)}, false);  // the state sees only itself
  return torch::cat({prefix, suffix}, 1);                                   // (H+1, N+H+1)
}

Pi0ExpertOutput Pi0Expert::forward(const at::Tensor& x_t, const at::Tensor& t, const at::Tensor& state,
                                   const KVCache& cache, AttentionTap* tap) {
  const Pi0Config& c = impl_->config;
  const auto& g = c.expert;
  const std::int64_t H = c.chunk_size, A = c.max_action_dim, D = g.head_dim;
  if (!x_t.defined() || x_t.dim() != 3 || x_t.size(1) != H || x_t.size(2) != A)
    throw std::invalid_argument("pi0 expert: x_t has shape " +
                                (x_t.defined() ? shape_str(x_t.sizes()) : std::string("undefined")) + ", expected [B, " +
                                std::to_string(H) + ", " + std::to_string(A) + "]");
  const std::int64_t B = x_t.size(0);
  if (!t.defined() || t.dim() != 1 || t.size(0) != B)
    throw std::invalid_argument("pi0 expert: t has shape " + (t.defined() ? shape_str(t.sizes()) : std::string("undefined")) +
                                ", expected [" + std::to_string(B) + "]");
  if (!state.defined() || state.dim() != 2 || (state.size(0) != B && state.size(0) != 1) ||
      state.size(1) != c.max_state_dim)
    throw std::invalid_argument("pi0 expert: state has shape " +
                                (state.defined() ? shape_str(state.sizes()) : std::string("undefined")) + ", expected [" +
                                std::to_string(B) + " or 1, " + std::to_string(c.max_state_dim) + "]");
  if (cache.n_layers() != g.n_layers)
    throw std::invalid_argument("pi0 expert: cache has " + std::to_string(cache.n_layers()) + " layers, expected " +
                                std::to_string(g.n_layers));
  const std::int64_t N = cache.n_positions();
  for (std::int64_t l = 0; l < g.n_layers; ++l) {
    const auto& k = cache.keys[l];
    const auto& v = cache.values[l];
    const bool ok = k.defined() && v.defined() && k.dim() == 4 && k.sizes() == v.sizes() &&
                    (k.size(0) == B || k.size(0) == 1) && k.size(1) == g.n_kv_heads && k.size(2) == N && k.size(3) == D;
    if (!ok)
      throw std::invalid_argument("pi0 expert: cache keys/values[" + std::to_string(l) + "] have shape " +
                                  (k.defined() ? shape_str(k.sizes()) : std::string("undefined")) + " / " +
                                  (v.defined() ? shape_str(v.sizes()) : std::string("undefined")) + ", expected [" +
                                  std::to_string(B) + " or 1, " + std::to_string(g.n_kv_heads) + ", " +
                                  std::to_string(N) + ", " + std::to_string(D) + "]");
  }
  auto valid = cache.attend_mask();  // (N) bool
  const std::int64_t n_valid = valid.sum().item<std::int64_t>();
  if (n_valid == 0) throw std::invalid_argument("pi0 expert: every cache position is padding");

  auto mask = suffix_mask(valid, H);                                             // (H+1, N+H+1)
  auto tables = common::rope_tables(torch::arange(n_valid, n_valid + H + 1, torch::kLong), D, g.rope_base);

  // Suffix embedding: [state_proj(state) ; action_time_mlp_out(silu(action_time_mlp_in([action_in_proj(x_t), temb(t)])))].
  auto& hd = impl_->root->heads;
  auto s = hd->state_proj(state.to(torch::kFloat)).unsqueeze(1).expand({B, 1, g.width});            // (B, 1, W)
  auto a = hd->action_in_proj(x_t.to(torch::kFloat));                                                // (B, H, W)
  auto temb = common::time_embedding(t, g.width, c.min_period, c.max_period).unsqueeze(1).expand({B, H, g.width});
  auto at = hd->action_time_mlp_out(torch::silu(hd->action_time_mlp_in(torch::cat({a, temb}, 2))));  // (B, H, W)
  auto h = torch::cat({s, at}, 1);                                                                    // (B, H+1, W)

  auto& stack = impl_->root->stack;
  for (std::int64_t l = 0; l < g.n_layers; ++l) {
    auto& layer = stack->typed[l];
    auto& attn = layer->self_attn;
    auto xn = layer->input_layernorm(h);
    auto q = common::rope_apply(common::split_heads(attn->q_proj(xn), g.n_heads, D), tables.first, tables.second);
    auto k = common::rope_apply(common::split_heads(attn->k_proj(xn), g.n_kv_heads, D), tables.first, tables.second);
    auto v = common::split_heads(attn->v_proj(xn), g.n_kv_heads, D);
    auto kk = torch::cat({cache.keys[l].expand({B, -1, -1, -1}), k}, 2);    // (B, Hkv, N+H+1, D)
    auto vv = torch::cat({cache.values[l].expand({B, -1, -1, -1}), v}, 2);
    torch::Tensor probs;
    const bool want = tap && l == g.n_layers - 1;
    auto att = common::gqa_attention(q, kk, vv, mask, want ? &probs : nullptr);  // (B, H+1, Hq*D)
    if (want) {
      auto p = probs.narrow(2, 1, H).narrow(3, 0, N);                        // action queries -> prefix (B, Hq, H, N)
      tap->probs = p / p.sum(-1, /*keepdim=*/true).clamp_min(1e-30);
    }
    h = h + attn->o_proj(att);
    h = h + layer->mlp(layer->post_attention_layernorm(h));
  }
  Pi0ExpertOutput out;
  out.pre_velocity = stack->norm(h).narrow(1, 1, H);       // (B, H, W)
  out.velocity = hd->action_out_proj(out.pre_velocity);    // (B, H, A)
  return out;
}

Pi0Head::Pi0Head(Pi0Expert& expert, at::Tensor state) : expert_(expert), state_(std::move(state)) {
  const auto& c = expert.config();
  if (!state_.defined() || state_.dim() != 2 || state_.size(1) != c.max_state_dim)
    throw std::invalid_argument("pi0 head: state has shape " +
                                (state_.defined() ? shape_str(state_.sizes()) : std::string("undefined")) +
                                ", expected [1 or B, " + std::to_string(c.max_state_dim) + "]");
}

at::Tensor Pi0Head::velocity(const at::Tensor& x_t, const at::Tensor& t, const KVCache& cache, AttentionTap* tap) {
  return forward(x_t, t, cache, tap).velocity;
}

Pi0ExpertOutput Pi0Head::forward(const at::Tensor& x_t, const at::Tensor& t, const KVCache& cache, AttentionTap* tap) {
  return expert_.forward(x_t, t, state_, cache, tap);
}

std::int64_t Pi0Head::chunk_size() const { return expert_.config().chunk_size; }
std::int64_t Pi0Head::action_dim() const { return expert_.config().max_action_dim; }
std::int64_t Pi0Head::executed_action_dim() const { return expert_.config().action_dim; }

}  // namespace pi0
}  // namespace guard
