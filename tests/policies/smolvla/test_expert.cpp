// Tests of the SmolVLA action expert against a naive second implementation
// (per-head loops, explicit repeat_interleave GQA, explicit masks), plus mask,
// padding, cache-edit and cache-gradient properties.
#include <gtest/gtest.h>
#include <torch/torch.h>

#include <cmath>
#include <map>

#include "guard/core/flow_sampler.h"
#include "guard/policies/smolvla/expert.h"

using guard::KVCache;
using guard::TokenKind;
using guard::smolvla::ActionExpert;
using guard::smolvla::ExpertConfig;

namespace {

ExpertConfig tiny_config() {
  ExpertConfig c;
  c.n_layers = 4;
  c.width = 48;
  c.n_heads = 6;
  c.n_kv_heads = 2;
  c.head_dim = 8;
  c.mlp_dim = 64;
  c.chunk_size = 5;
  c.max_action_dim = 6;
  return c;
}

// [4 visual | 3 language | 2 padding | 1 state] = 10 positions.
std::vector<TokenKind> tiny_kinds() {
  using K = TokenKind;
  return {K::kVisual, K::kVisual, K::kVisual, K::kVisual, K::kLanguage, K::kLanguage, K::kLanguage,
          K::kPadding, K::kPadding, K::kOther};
}

KVCache random_cache(const ExpertConfig& c, std::int64_t B, const std::vector<TokenKind>& kinds, std::uint64_t seed) {
  KVCache cache;
  cache.kinds = kinds;
  const auto N = static_cast<std::int64_t>(kinds.size());
  for (std::int64_t l = 0; l < c.n_layers; ++l) {
    cache.keys.push_back(guard::gaussian_noise({B, c.n_kv_heads, N, c.head_dim}, seed + 2 * l));
    cache.values.push_back(guard::gaussian_noise({B, c.n_kv_heads, N, c.head_dim}, seed + 2 * l + 1));
  }
  return cache;
}

// Keeps only the non-padding positions of a cache.
KVCache compact(const KVCache& cache) {
  std::vector<std::int64_t> keep;
  KVCache out;
  for (std::size_t i = 0; i < cache.kinds.size(); ++i)
    if (cache.kinds[i] != TokenKind::kPadding) {
      keep.push_back(static_cast<std::int64_t>(i));
      out.kinds.push_back(cache.kinds[i]);
    }
  auto idx = torch::tensor(keep, torch::kLong);
  for (std::int64_t l = 0; l < cache.n_layers(); ++l) {
    out.keys.push_back(cache.keys[l].index_select(2, idx));
    out.values.push_back(cache.values[l].index_select(2, idx));
  }
  return out;
}

// Naive reference: per query head, explicit RoPE by cos/sin formula, explicit masks.
struct Naive {
  std::map<std::string, torch::Tensor> p;
  ExpertConfig c;
  torch::Tensor W(const std::string& k) const { return p.at(k); }
  torch::Tensor lin(const torch::Tensor& x, const std::string& name, bool bias) const {
    auto y = torch::matmul(x, W(name + ".weight").t());
    return bias ? y + W(name + ".bias") : y;
  }
  torch::Tensor rms(const torch::Tensor& x, const std::string& name) const {
    return W(name + ".weight") * x / torch::sqrt(x.pow(2).mean(-1, true) + c.rms_norm_eps);
  }
  // x (S, D) at integer positions pos (S).
  torch::Tensor rope(const torch::Tensor& x, const std::vector<double>& pos) const {
    auto out = x.clone();
    const auto D = x.size(1), half = D / 2;
    for (std::int64_t s = 0; s < x.size(0); ++s)
      for (std::int64_t j = 0; j < half; ++j) {
        const double ang = pos[s] / std::pow(c.rope_base, 2.0 * j / D);
        const double x1 = x[s][j].item<double>(), x2 = x[s][j + half].item<double>();
        out[s][j] = x1 * std::cos(ang) - x2 * std::sin(ang);
        out[s][j + half] = x2 * std::cos(ang) + x1 * std::sin(ang);
      }
    return out;
  }
  // Velocity for batch element b.
  torch::Tensor velocity(const torch::Tensor& x, double t, const KVCache& cache, std::int64_t b,
                         torch::Tensor* last_cross_probs) const {
    const std::string E = "model.vlm_with_expert.lm_expert.";
    const auto H = c.chunk_size, D = c.head_dim, N = cache.n_positions();
    const auto G = c.n_heads / c.n_kv_heads;
    std::int64_t n_valid = 0;
    for (auto k : cache.kinds) n_valid += k != TokenKind::kPadding;
    // time embedding by formula
    auto temb = torch::zeros({c.width}, torch::kDouble);
    const auto half = c.width / 2;
    for (std::int64_t i = 0; i < half; ++i) {
      const double frac = half == 1 ? 0.0 : static_cast<double>(i) / (half - 1);
      const double period = c.min_period * std::pow(c.max_period / c.min_period, frac);
      temb[i] = std::sin(2 * M_PI * t / period);
      temb[i + half] = std::cos(2 * M_PI * t / period);
    }
    auto a = lin(x[b], "model.action_in_proj", true);  // (H, W)
    auto cat = torch::cat({a, temb.to(torch::kFloat).unsqueeze(0).expand({H, c.width})}, 1);
    auto h = lin(torch::silu(lin(cat, "model.action_time_mlp_in", true)), "model.action_time_mlp_out", true);
    for (std::int64_t l = 0; l < c.n_layers; ++l) {
      const std::string L = E + "layers." + std::to_string(l) + ".";
      auto xn = rms(h, L + "input_layernorm");
      auto q = lin(xn, L + "self_attn.q_proj", false);  // (H, Hq*D)
      const bool self = c.is_self_attn_layer(l);
      std::vector<double> qpos(H);
      for (std::int64_t i = 0; i < H; ++i) qpos[i] = self ? n_valid + i : i;
      torch::Tensor keys, vals;  // (M, Hkv*D) and visibility (H, M)
      torch::Tensor vis;
      std::vector<double> kpos_self(qpos);
      auto ck = cache.keys[l][b].permute({1, 0, 2}).reshape({N, c.n_kv_heads * D});
      auto cv = cache.values[l][b].permute({1, 0, 2}).reshape({N, c.n_kv_heads * D});
      auto prefix_vis = torch::zeros({H, N}, torch::kBool);
      for (std::int64_t i = 0; i < H; ++i)
        for (std::int64_t j = 0; j < N; ++j) prefix_vis[i][j] = cache.kinds[j] != TokenKind::kPadding;
      if (self) {
        auto ek = lin(xn, L + "self_attn.k_proj", false);
        auto ev = lin(xn, L + "self_attn.v_proj", false);
        std::vector<torch::Tensor> ekr;
        for (std::int64_t g = 0; g < c.n_kv_heads; ++g) ekr.push_back(rope(ek.narrow(1, g * D, D), kpos_self));
        keys = torch::cat({ck, torch::cat(ekr, 1)}, 0);
        vals = torch::cat({cv, ev}, 0);
        auto causal = torch::zeros({H, H}, torch::kBool);
        for (std::int64_t i = 0; i < H; ++i)
          for (std::int64_t j = 0; j <= i; ++j) causal[i][j] = true;
        vis = torch::cat({prefix_vis, causal}, 1);
      } else {
        keys = lin(ck, L + "self_attn.k_proj", false);
        vals = lin(cv, L + "self_attn.v_proj", false);
        vis = prefix_vis;
      }
      std::vector<torch::Tensor> heads, probs;
      for (std::int64_t hq = 0; hq < c.n_heads; ++hq) {
        const auto g = hq / G;
        auto qh = rope(q.narrow(1, hq * D, D), qpos);
        auto kh = keys.narrow(1, g * D, D);
        auto vh = vals.narrow(1, g * D, D);
        auto s = torch::matmul(qh, kh.t()) / std::sqrt(static_cast<double>(D));
        s = torch::where(vis, s, torch::full_like(s, -1e30));
        auto pr = torch::softmax(s, 1);
        probs.push_back(pr.narrow(1, 0, N));
        heads.push_back(torch::matmul(pr, vh));
      }
      if (!self && last_cross_probs) *last_cross_probs = torch::stack(probs, 0);  // (Hq, H, N)
      h = h + lin(torch::cat(heads, 1), L + "self_attn.o_proj", false);
      auto m = rms(h, L + "post_attention_layernorm");
      h = h + lin(torch::silu(lin(m, L + "mlp.gate_proj", false)) * lin(m, L + "mlp.up_proj", false),
                  L + "mlp.down_proj", false);
    }
    h = rms(h, E + "norm");
    return lin(h, "model.action_out_proj", true);
  }
};

Naive naive_of(const ActionExpert& e) {
  Naive n;
  n.c = e.config();
  for (auto& kv : e.named_parameters()) n.p[kv.first] = kv.second.detach();
  return n;
}

double max_abs_diff(const torch::Tensor& a, const torch::Tensor& b) { return (a - b).abs().max().item<double>(); }

}  // namespace

TEST(SmolvlaExpertConfig, DefaultsAreSmolvlaBase) {
  ExpertConfig c;
  EXPECT_TRUE(c.problems().empty());
  EXPECT_EQ(c.n_layers, 16);
  EXPECT_EQ(c.width, 720);
  EXPECT_EQ(c.n_heads * c.head_dim, 960);
  EXPECT_EQ(c.n_kv_heads * c.head_dim, 320);
  EXPECT_TRUE(c.is_self_attn_layer(0));
  EXPECT_FALSE(c.is_self_attn_layer(15));
}

TEST(SmolvlaExpertConfig, ProblemsListsEveryBadField) {
  ExpertConfig c = tiny_config();
  c.n_heads = 7;           // not a multiple of n_kv_heads = 2
  c.head_dim = 7;          // odd
  c.chunk_size = 0;        // not positive
  c.self_attn_every_n_layers = -1;
  const auto p = c.problems();
  EXPECT_EQ(p.size(), 4u);
  EXPECT_THROW(ActionExpert(c, 0), std::invalid_argument);
}

TEST(SmolvlaExpert, ParameterNamesAndShapesFollowLerobot) {
  const ExpertConfig c = tiny_config();
  ActionExpert e(c, 1);
  std::map<std::string, std::vector<std::int64_t>> shapes;
  for (auto& kv : e.named_parameters()) shapes[kv.first] = kv.second.sizes().vec();
  const std::string L = "model.vlm_with_expert.lm_expert.layers.";
  const std::int64_t q = c.n_heads * c.head_dim, kv = c.n_kv_heads * c.head_dim;
  EXPECT_EQ(shapes.at(L + "0.self_attn.q_proj.weight"), (std::vector<std::int64_t>{q, c.width}));
  EXPECT_EQ(shapes.at(L + "0.self_attn.k_proj.weight"), (std::vector<std::int64_t>{kv, c.width}));  // even: from expert
  EXPECT_EQ(shapes.at(L + "1.self_attn.k_proj.weight"), (std::vector<std::int64_t>{kv, kv}));        // odd: from VLM cache
  EXPECT_EQ(shapes.at(L + "1.self_attn.v_proj.weight"), (std::vector<std::int64_t>{kv, kv}));
  EXPECT_EQ(shapes.at(L + "3.self_attn.o_proj.weight"), (std::vector<std::int64_t>{c.width, q}));
  EXPECT_EQ(shapes.at(L + "2.mlp.gate_proj.weight"), (std::vector<std::int64_t>{c.mlp_dim, c.width}));
  EXPECT_EQ(shapes.at(L + "2.mlp.down_proj.weight"), (std::vector<std::int64_t>{c.width, c.mlp_dim}));
  EXPECT_EQ(shapes.at(L + "2.post_attention_layernorm.weight"), (std::vector<std::int64_t>{c.width}));
  EXPECT_EQ(shapes.at("model.vlm_with_expert.lm_expert.norm.weight"), (std::vector<std::int64_t>{c.width}));
  EXPECT_EQ(shapes.at("model.action_in_proj.weight"), (std::vector<std::int64_t>{c.width, c.max_action_dim}));
  EXPECT_EQ(shapes.at("model.action_out_proj.bias"), (std::vector<std::int64_t>{c.max_action_dim}));
  EXPECT_EQ(shapes.at("model.action_time_mlp_in.weight"), (std::vector<std::int64_t>{c.width, 2 * c.width}));
  EXPECT_EQ(shapes.at("model.action_time_mlp_out.weight"), (std::vector<std::int64_t>{c.width, c.width}));
  EXPECT_EQ(shapes.count(L + "0.self_attn.q_proj.bias"), 0u);  // no bias in expert linears
  // Closed-form count: per layer q,o + k,v + MLP + 2 norms; final norm; suffix heads.
  std::int64_t n = 0;
  for (std::int64_t l = 0; l < c.n_layers; ++l) {
    const std::int64_t kv_in = c.is_self_attn_layer(l) ? c.width : kv;
    n += 2 * q * c.width + 2 * kv * kv_in + 3 * c.width * c.mlp_dim + 2 * c.width;
  }
  n += c.width;
  n += (c.max_action_dim + 1) * c.width + (c.width + 1) * c.max_action_dim + (2 * c.width + 1) * c.width +
       (c.width + 1) * c.width;
  EXPECT_EQ(e.parameter_count(), n);
  EXPECT_EQ(shapes.size(), static_cast<std::size_t>(c.n_layers * 9 + 1 + 8));
}

TEST(SmolvlaExpert, SeededInitIsDeterministicAndFrozen) {
  ActionExpert a(tiny_config(), 7), b(tiny_config(), 7), d(tiny_config(), 8);
  auto pa = a.parameters(), pb = b.parameters(), pd = d.parameters();
  bool any_diff = false;
  for (std::size_t i = 0; i < pa.size(); ++i) {
    EXPECT_TRUE(torch::equal(pa[i], pb[i]));
    EXPECT_FALSE(pa[i].requires_grad());
    any_diff = any_diff || !torch::equal(pa[i], pd[i]);
  }
  EXPECT_TRUE(any_diff);
  a.set_trainable(true);
  for (auto& p : a.parameters()) EXPECT_TRUE(p.requires_grad());
}

TEST(SmolvlaExpert, TimeEmbeddingClosedForm) {
  auto t = torch::tensor({0.0f, 0.37f});
  auto e = ActionExpert::time_embedding(t, 8, 4e-3, 4.0);  // (2, 8)
  ASSERT_EQ(e.sizes(), (std::vector<std::int64_t>{2, 8}));
  for (int i = 0; i < 4; ++i) {
    const double period = 4e-3 * std::pow(1000.0, i / 3.0);
    EXPECT_NEAR(e[1][i].item<double>(), std::sin(2 * M_PI * 0.37 / period), 1e-5);
    EXPECT_NEAR(e[1][i + 4].item<double>(), std::cos(2 * M_PI * 0.37 / period), 1e-5);
    EXPECT_NEAR(e[0][i].item<double>(), 0.0, 1e-7);
    EXPECT_NEAR(e[0][i + 4].item<double>(), 1.0, 1e-7);
  }
}

TEST(SmolvlaExpert, MatchesNaiveReferenceAndTap) {
  const ExpertConfig c = tiny_config();
  ActionExpert e(c, 3);
  const std::int64_t B = 2;
  auto cache = random_cache(c, B, tiny_kinds(), 100);
  auto x = guard::gaussian_noise({B, c.chunk_size, c.max_action_dim}, 5);
  auto t = torch::tensor({0.8f, 0.3f});
  guard::AttentionTap tap;
  auto out = e.forward(x, t, cache, &tap);
  ASSERT_EQ(out.velocity.sizes(), (std::vector<std::int64_t>{B, c.chunk_size, c.max_action_dim}));
  ASSERT_EQ(out.pre_velocity.sizes(), (std::vector<std::int64_t>{B, c.chunk_size, c.width}));
  ASSERT_EQ(tap.probs.sizes(), (std::vector<std::int64_t>{B, c.n_heads, c.chunk_size, cache.n_positions()}));
  Naive ref = naive_of(e);
  for (std::int64_t b = 0; b < B; ++b) {
    torch::Tensor ref_probs;
    auto v = ref.velocity(x, t[b].item<double>(), cache, b, &ref_probs);
    EXPECT_LT(max_abs_diff(out.velocity[b], v), 1e-4) << "batch " << b;
    EXPECT_LT(max_abs_diff(tap.probs[b], ref_probs), 1e-5) << "batch " << b;
  }
  // Tap rows are distributions over valid positions; padding gets exactly 0.
  EXPECT_LT(max_abs_diff(tap.probs.sum(-1), torch::ones({B, c.n_heads, c.chunk_size})), 1e-5);
  EXPECT_EQ(tap.probs.select(3, 7).abs().max().item<float>(), 0.0f);
  EXPECT_EQ(tap.probs.select(3, 8).abs().max().item<float>(), 0.0f);
  // velocity() is forward().velocity.
  EXPECT_TRUE(torch::equal(e.velocity(x, t, cache, nullptr), out.velocity));
}

// A batch-1 cache is shared by a batch of chunks: the same velocities, pre-velocities and
// tap as the cache repeated over the batch, and the same cache gradient (the repeated
// cache's gradients summed over the batch).
TEST(SmolvlaExpert, SharedBatchOneCacheEqualsTheRepeatedCache) {
  const ExpertConfig c = tiny_config();
  ActionExpert e(c, 13);
  const std::int64_t B = 5;
  const auto base = random_cache(c, 1, tiny_kinds(), 500);
  auto x = guard::gaussian_noise({B, c.chunk_size, c.max_action_dim}, 14);
  auto t = torch::tensor({0.9f, 0.7f, 0.5f, 0.3f, 0.1f});
  auto one = base.detached_leaves();
  auto rep = base.repeat_batch(B).detached_leaves();
  guard::AttentionTap tap1, tapB;
  auto o1 = e.forward(x, t, one, &tap1);
  auto oB = e.forward(x, t, rep, &tapB);
  EXPECT_LT(max_abs_diff(o1.velocity, oB.velocity), 1e-6);
  EXPECT_LT(max_abs_diff(o1.pre_velocity, oB.pre_velocity), 1e-6);
  EXPECT_LT(max_abs_diff(tap1.probs, tapB.probs), 1e-6);
  (o1.velocity.pow(2).sum()).backward();
  (oB.velocity.pow(2).sum()).backward();
  for (std::size_t l = 0; l < one.keys.size(); ++l) {
    ASSERT_TRUE(one.keys[l].grad().defined());
    EXPECT_LT(max_abs_diff(one.keys[l].grad()[0], rep.keys[l].grad().sum(0)), 1e-5) << "keys " << l;
    EXPECT_LT(max_abs_diff(one.values[l].grad()[0], rep.values[l].grad().sum(0)), 1e-5) << "values " << l;
  }
  // a cache of another batch is refused
  EXPECT_THROW(e.forward(x, t, base.repeat_batch(2), nullptr), std::invalid_argument);
}

TEST(SmolvlaExpert, AllSelfAttentionTapsPrefixColumnsOfLastLayer) {
  ExpertConfig c = tiny_config();
  c.self_attn_every_n_layers = 1;  // every layer self-attention
  ActionExpert e(c, 4);
  auto cache = random_cache(c, 1, tiny_kinds(), 40);
  auto x = guard::gaussian_noise({1, c.chunk_size, c.max_action_dim}, 6);
  guard::AttentionTap tap;
  e.velocity(x, torch::tensor({0.5f}), cache, &tap);
  ASSERT_EQ(tap.probs.sizes(), (std::vector<std::int64_t>{1, c.n_heads, c.chunk_size, cache.n_positions()}));
  // The prefix part of a joint softmax sums to less than 1 (the rest is on the chunk).
  auto s = tap.probs.sum(-1);
  EXPECT_LT(s.max().item<float>(), 1.0f);
  EXPECT_GT(s.min().item<float>(), 0.0f);
}

TEST(SmolvlaExpert, CausalWithinTheChunk) {
  const ExpertConfig c = tiny_config();
  ActionExpert e(c, 9);
  auto cache = random_cache(c, 1, tiny_kinds(), 200);
  auto x = guard::gaussian_noise({1, c.chunk_size, c.max_action_dim}, 10);
  auto t = torch::tensor({0.6f});
  auto v0 = e.velocity(x, t, cache, nullptr);
  const std::int64_t j = 2;
  auto x2 = x.clone();
  x2[0][j] += 1.0;
  auto v1 = e.velocity(x2, t, cache, nullptr);
  EXPECT_LT(max_abs_diff(v0.narrow(1, 0, j), v1.narrow(1, 0, j)), 1e-6);   // earlier actions blind to j
  for (std::int64_t i = j; i < c.chunk_size; ++i)
    EXPECT_GT(max_abs_diff(v0[0][i], v1[0][i]), 1e-4) << "action " << i;  // j and later see it
}

TEST(SmolvlaExpert, PaddingIsInvisibleAndPositionsSkipIt) {
  const ExpertConfig c = tiny_config();
  ActionExpert e(c, 11);
  auto cache = random_cache(c, 1, tiny_kinds(), 300);
  auto x = guard::gaussian_noise({1, c.chunk_size, c.max_action_dim}, 12);
  auto t = torch::tensor({0.4f});
  auto v0 = e.velocity(x, t, cache, nullptr);
  // Garbage in the padding slots changes nothing.
  auto garbage = cache.clone();
  for (std::int64_t l = 0; l < c.n_layers; ++l) {
    garbage.keys[l].narrow(2, 7, 2).fill_(50.0);
    garbage.values[l].narrow(2, 7, 2).normal_(0.0, 100.0);
  }
  EXPECT_LT(max_abs_diff(v0, e.velocity(x, t, garbage, nullptr)), 1e-6);
  // Removing the padding slots (so the suffix RoPE offset is the same) gives the same velocity.
  EXPECT_LT(max_abs_diff(v0, e.velocity(x, t, compact(cache), nullptr)), 1e-5);
  // Relabelling a padding slot as language makes it visible.
  auto relabelled = garbage;
  relabelled.kinds[7] = TokenKind::kLanguage;
  EXPECT_GT(max_abs_diff(v0, e.velocity(x, t, relabelled, nullptr)), 1e-3);
}

TEST(SmolvlaExpert, EditingTheCacheChangesTheVelocity) {
  const ExpertConfig c = tiny_config();
  ActionExpert e(c, 13);
  auto cache = random_cache(c, 1, tiny_kinds(), 400);
  auto x = guard::gaussian_noise({1, c.chunk_size, c.max_action_dim}, 14);
  auto t = torch::tensor({0.9f});
  auto v0 = e.velocity(x, t, cache, nullptr);
  for (std::int64_t l : {0, 1, 3}) {  // a self layer, a cross layer, the last layer
    auto edited = cache.clone();
    edited.values[l].narrow(2, 1, 1).mul_(-2.0);  // one visual position's values
    EXPECT_GT(max_abs_diff(v0, e.velocity(x, t, edited, nullptr)), 1e-4) << "layer " << l;
  }
}

TEST(SmolvlaExpert, CacheGradientReachesVisualAndLanguagePositions) {
  const ExpertConfig c = tiny_config();
  ActionExpert e(c, 15);
  auto cache = random_cache(c, 1, tiny_kinds(), 500).detached_leaves();
  auto x = guard::gaussian_noise({1, c.chunk_size, c.max_action_dim}, 16);
  auto v = e.velocity(x, torch::tensor({0.7f}), cache, nullptr);
  auto dir = guard::gaussian_noise(v.sizes().vec(), 17);
  (v * dir).sum().backward();
  for (auto& p : e.parameters()) EXPECT_FALSE(p.grad().defined());  // frozen: no parameter grads
  for (std::int64_t l = 0; l < c.n_layers; ++l) {
    auto gk = cache.keys[l].grad(), gv = cache.values[l].grad();
    ASSERT_TRUE(gk.defined() && gv.defined());
    for (std::int64_t n : {0, 3, 4, 6, 9}) {  // visual, language, state
      EXPECT_GT(gv.select(2, n).abs().sum().item<double>(), 0.0) << "layer " << l << " pos " << n;
      EXPECT_GT(gk.select(2, n).abs().sum().item<double>(), 0.0) << "layer " << l << " pos " << n;
    }
    EXPECT_EQ(gv.narrow(2, 7, 2).abs().sum().item<double>(), 0.0);  // padding
    EXPECT_EQ(gk.narrow(2, 7, 2).abs().sum().item<double>(), 0.0);
  }
  // Central finite difference along a random direction of layer-1 values.
  auto base = random_cache(c, 1, tiny_kinds(), 500);
  auto u = guard::gaussian_noise(base.values[1].sizes().vec(), 18);
  const double eps = 1e-2;
  auto plus = base.clone(), minus = base.clone();
  plus.values[1] += eps * u;
  minus.values[1] -= eps * u;
  torch::NoGradGuard ng;
  const double fd = (((e.velocity(x, torch::tensor({0.7f}), plus, nullptr) -
                       e.velocity(x, torch::tensor({0.7f}), minus, nullptr)) * dir).sum().item<double>()) / (2 * eps);
  const double an = (cache.values[1].grad() * u).sum().item<double>();
  EXPECT_NEAR(fd, an, 2e-2 * std::abs(an) + 1e-4);
}

TEST(SmolvlaExpert, RejectsMisshapenInputs) {
  const ExpertConfig c = tiny_config();
  ActionExpert e(c, 19);
  auto cache = random_cache(c, 1, tiny_kinds(), 600);
  auto x = guard::gaussian_noise({1, c.chunk_size, c.max_action_dim}, 20);
  EXPECT_THROW(e.velocity(x.narrow(2, 0, 3), torch::tensor({0.5f}), cache, nullptr), std::invalid_argument);
  EXPECT_THROW(e.velocity(x, torch::tensor({0.5f, 0.2f}), cache, nullptr), std::invalid_argument);
  auto short_cache = cache;
  short_cache.keys.pop_back();
  short_cache.values.pop_back();
  EXPECT_THROW(e.velocity(x, torch::tensor({0.5f}), short_cache, nullptr), std::invalid_argument);
}

TEST(SmolvlaExpert, SamplesAChunkDeterministically) {
  const ExpertConfig c = tiny_config();
  ActionExpert e(c, 21);
  auto cache = random_cache(c, 1, tiny_kinds(), 700);
  auto noise = guard::gaussian_noise({1, c.chunk_size, c.max_action_dim}, 22);
  auto a = guard::sample_flow(e, cache, noise, 10);
  auto b = guard::sample_flow(e, cache, noise, 10);
  EXPECT_TRUE(torch::equal(a, b));
  EXPECT_TRUE(torch::isfinite(a).all().item<bool>());
  EXPECT_GT(max_abs_diff(a, noise), 1e-3);
}
