// Pi0 architecture properties that need no reference: the cache layout and
// labels, a fully bidirectional prefix with padding masked, the suffix block
// mask (state sees prefix + itself; actions see prefix, state and every
// action), broadcasting of a batch-1 cache and state, the attention tap, the
// gradient to the cache, and GUARD's probe running on Pi0Head.
#include <gtest/gtest.h>
#include <torch/torch.h>

#include "guard/core/flow_sampler.h"
#include "guard/policies/pi0/config.h"
#include "guard/policies/pi0/overhead.h"
#include "guard/policies/pi0/policy.h"
#include "guard/probe/guard_probe.h"
#include "policies/pi0/fixtures.h"

using namespace guard;
using namespace guard::pi0;
using pi0_test::max_abs_diff;

namespace {

struct Fixture {
  Pi0Config c = Pi0Config::tiny();
  Pi0 policy{c, 3};
};

at::Tensor valid_cols(const at::Tensor& kv, const std::vector<TokenKind>& kinds) {
  std::vector<std::int64_t> idx;
  for (std::size_t i = 0; i < kinds.size(); ++i)
    if (kinds[i] != TokenKind::kPadding) idx.push_back(static_cast<std::int64_t>(i));
  return kv.index_select(2, torch::tensor(idx, torch::kLong));
}

}  // namespace

TEST(Pi0Model, CacheHasOneKvHeadPerLayerAndModalityLabels) {
  Fixture f;
  auto out = f.policy.encode(pi0_test::inputs(f.c, 2, 3, 1));
  const auto T = f.c.vision.n_patches(), L = f.c.tokenizer_max_length, N = f.c.n_cameras * T + L;
  ASSERT_EQ(out.cache.n_layers(), f.c.text.n_layers);
  EXPECT_EQ(out.cache.keys[0].sizes(), (std::vector<std::int64_t>{2, f.c.text.n_kv_heads, N, f.c.text.head_dim}));
  ASSERT_EQ(out.cache.n_positions(), N);
  for (std::int64_t i = 0; i < N; ++i) {
    const TokenKind want = i < f.c.n_cameras * T ? TokenKind::kVisual
                           : i < f.c.n_cameras * T + 3 ? TokenKind::kLanguage
                                                       : TokenKind::kPadding;
    EXPECT_EQ(out.cache.kinds[i], want) << i;
  }
  EXPECT_TRUE(out.cache.positions(TokenKind::kOther).empty());  // the state is in the suffix
  EXPECT_EQ(out.pooled.sizes(), (std::vector<std::int64_t>{2, f.c.text.width}));
  out.cache.validate();
  EXPECT_EQ(f.policy.parameter_count(), pi0_parameter_count(f.c).total());
}

TEST(Pi0Model, PrefixIsBidirectionalAndPaddingIsMasked) {
  Fixture f;
  auto in = pi0_test::inputs(f.c, 1, 3, 2);
  auto base = f.policy.encode(in);
  // the last real token changes the first camera's layer-1 keys: images see language (no causality)
  auto in2 = in;
  in2.tokens = in.tokens.clone();
  in2.tokens[0][2] = (in.tokens[0][2].item<std::int64_t>() + 5) % f.c.vocab_size;
  auto changed = f.policy.encode(in2);
  EXPECT_GT(max_abs_diff(base.cache.keys[1].narrow(2, 0, 1), changed.cache.keys[1].narrow(2, 0, 1)), 1e-5);
  // the last camera changes the first language token's layer-1 keys
  auto in3 = in;
  in3.images = in.images.clone();
  in3.images.select(1, f.c.n_cameras - 1).mul_(-1.0);
  auto changed3 = f.policy.encode(in3);
  const auto lang0 = f.c.n_cameras * f.c.vision.n_patches();
  EXPECT_GT(max_abs_diff(base.cache.keys[1].narrow(2, lang0, 1), changed3.cache.keys[1].narrow(2, lang0, 1)), 1e-5);
  // padded token ids change nothing at the valid positions, nor the pooled state
  auto in4 = in;
  in4.tokens = in.tokens.clone();
  in4.tokens[0][f.c.tokenizer_max_length - 1] = 9;
  auto padded = f.policy.encode(in4);
  for (std::int64_t l = 0; l < f.c.text.n_layers; ++l) {
    EXPECT_EQ(max_abs_diff(valid_cols(base.cache.keys[l], base.cache.kinds), valid_cols(padded.cache.keys[l], base.cache.kinds)), 0.0);
    EXPECT_EQ(max_abs_diff(valid_cols(base.cache.values[l], base.cache.kinds), valid_cols(padded.cache.values[l], base.cache.kinds)), 0.0);
  }
  EXPECT_EQ(max_abs_diff(base.pooled, padded.pooled), 0.0);
  // an absent camera is padding: its pixels change nothing valid
  auto in5 = in;
  in5.camera_present = {true, false};
  auto a = f.policy.encode(in5);
  in5.images = in.images.clone();
  in5.images.select(1, 1).mul_(0.3);
  auto b = f.policy.encode(in5);
  EXPECT_EQ(a.cache.positions(TokenKind::kVisual).size(), static_cast<std::size_t>(f.c.vision.n_patches()));
  EXPECT_EQ(max_abs_diff(valid_cols(a.cache.keys[1], a.cache.kinds), valid_cols(b.cache.keys[1], a.cache.kinds)), 0.0);
  // position ids skip padding: the first language token follows the last present camera token
  auto pos = Pi0Prefix::position_ids(a.cache.kinds);
  EXPECT_EQ(pos[lang0].item<std::int64_t>(), f.c.vision.n_patches());
}

TEST(Pi0Model, SuffixMaskIsTheBlockMaskOfTheNotes) {
  auto valid = torch::tensor({1, 0, 1}, torch::kBool);
  auto m = Pi0Expert::suffix_mask(valid, 3);  // rows [state, a0, a1, a2]; columns [p0, p1, p2, state, a0, a1, a2]
  const int want[4][7] = {{1, 0, 1, 1, 0, 0, 0}, {1, 0, 1, 1, 1, 1, 1}, {1, 0, 1, 1, 1, 1, 1}, {1, 0, 1, 1, 1, 1, 1}};
  for (int i = 0; i < 4; ++i)
    for (int j = 0; j < 7; ++j) EXPECT_EQ(m[i][j].item<bool>(), want[i][j] == 1) << i << "," << j;
}

TEST(Pi0Model, ActionsAreBidirectionalAndTheStateConditions) {
  Fixture f;
  auto out = f.policy.encode(pi0_test::inputs(f.c, 1, 3, 4));
  const auto H = f.c.chunk_size, A = f.c.max_action_dim;
  auto state = gaussian_noise({1, f.c.max_state_dim}, 5);
  auto head = f.policy.head(state);
  auto x = gaussian_noise({1, H, A}, 6);
  auto t = torch::tensor({0.4f});
  auto v = head.velocity(x, t, out.cache, nullptr);
  auto x2 = x.clone();
  x2[0][H - 1].add_(1.0);
  auto v2 = head.velocity(x2, t, out.cache, nullptr);
  EXPECT_GT(max_abs_diff(v[0][0], v2[0][0]), 1e-5);  // the first action sees the last
  auto head2 = f.policy.head(state * -1.0);
  EXPECT_GT(max_abs_diff(v, head2.velocity(x, t, out.cache, nullptr)), 1e-5);
  EXPECT_EQ(head.executed_action_dim(), f.c.action_dim);
  EXPECT_EQ(head.action_dim(), A);
  EXPECT_EQ(head.chunk_size(), H);
}

TEST(Pi0Model, BatchOneCacheAndStateBroadcastRowByRow) {
  Fixture f;
  auto out = f.policy.encode(pi0_test::inputs(f.c, 1, 4, 7));
  auto state = gaussian_noise({1, f.c.max_state_dim}, 8);
  auto head = f.policy.head(state);
  auto x = gaussian_noise({3, f.c.chunk_size, f.c.max_action_dim}, 9);
  auto t = torch::tensor({0.1f, 0.5f, 0.9f});
  auto all = head.velocity(x, t, out.cache, nullptr);
  for (int b = 0; b < 3; ++b) {
    auto one = head.velocity(x.narrow(0, b, 1), t.narrow(0, b, 1), out.cache, nullptr);
    EXPECT_LT(max_abs_diff(all.narrow(0, b, 1), one), 1e-5) << b;
  }
  // the tiled cache gives the same rows
  auto tiled = head.velocity(x, t, out.cache.repeat_batch(3), nullptr);
  EXPECT_LT(max_abs_diff(all, tiled), 1e-5);
}

TEST(Pi0Model, TapIsTheLastLayersActionToPrefixAttention) {
  Fixture f;
  auto out = f.policy.encode(pi0_test::inputs(f.c, 1, 3, 10));
  auto head = f.policy.head(gaussian_noise({1, f.c.max_state_dim}, 11));
  AttentionTap tap;
  head.velocity(gaussian_noise({2, f.c.chunk_size, f.c.max_action_dim}, 12), torch::tensor({0.3f, 0.7f}), out.cache, &tap);
  const auto N = out.cache.n_positions();
  ASSERT_EQ(tap.probs.sizes(), (std::vector<std::int64_t>{2, f.c.expert.n_heads, f.c.chunk_size, N}));
  EXPECT_LT((tap.probs.sum(-1) - 1).abs().max().item<double>(), 1e-5);
  for (std::int64_t i = 0; i < N; ++i)
    if (out.cache.kinds[i] == TokenKind::kPadding) EXPECT_EQ(tap.probs.select(3, i).abs().max().item<double>(), 0.0);
}

TEST(Pi0Model, GradientReachesValidCachePositionsOnly) {
  Fixture f;
  auto out = f.policy.encode(pi0_test::inputs(f.c, 1, 3, 13));
  auto head = f.policy.head(gaussian_noise({1, f.c.max_state_dim}, 14));
  auto leaves = out.cache.detached_leaves();
  auto chunk = sample_flow(head, leaves, gaussian_noise({1, f.c.chunk_size, f.c.max_action_dim}, 15),
                           static_cast<int>(f.c.num_steps), static_cast<int>(f.c.num_steps));
  executed_actions(head, chunk).norm().backward();
  for (std::int64_t l = 0; l < f.c.text.n_layers; ++l) {
    auto g = leaves.keys[l].grad().abs().sum({0, 1, 3});  // (N)
    for (std::int64_t i = 0; i < leaves.n_positions(); ++i) {
      if (leaves.kinds[i] == TokenKind::kPadding)
        EXPECT_EQ(g[i].item<double>(), 0.0) << l << "," << i;
      else
        EXPECT_GT(g[i].item<double>(), 0.0) << l << "," << i;
    }
  }
}

TEST(Pi0Model, GuardProbeRunsOnPi0Head) {
  Fixture f;
  auto out = f.policy.encode(pi0_test::inputs(f.c, 1, 3, 16));
  auto head = f.policy.head(gaussian_noise({1, f.c.max_state_dim}, 17));
  ProbeConfig cfg;
  GuardProbe probe(cfg);
  probe.reset(1);
  SaliencyPass pass;
  auto noise = gaussian_noise({1, f.c.chunk_size, f.c.max_action_dim}, 18);
  ProbeStep s = probe.step(head, out.cache, noise, &pass);
  EXPECT_TRUE(s.ok);
  for (double x : s.features()) EXPECT_TRUE(std::isfinite(x));
  // the probe's chunk is the plain sampler's
  EXPECT_LT(max_abs_diff(pass.actions, f.policy.sample(out.cache, head.state(), noise)), 1e-5);
}

TEST(Pi0Model, InvalidInputsAreNamed) {
  Fixture f;
  auto out = f.policy.encode(pi0_test::inputs(f.c, 1, 3, 19));
  auto head = f.policy.head(torch::zeros({1, f.c.max_state_dim}));
  try {
    head.velocity(torch::zeros({1, f.c.chunk_size + 1, f.c.max_action_dim}), torch::zeros({1}), out.cache, nullptr);
    FAIL();
  } catch (const std::invalid_argument& e) {
    EXPECT_NE(std::string(e.what()).find("x_t has shape"), std::string::npos) << e.what();
  }
  EXPECT_THROW(f.policy.head(torch::zeros({1, 3})), std::invalid_argument);
  auto bad = f.c;
  bad.expert.head_dim = 4;
  try {
    bad.validate();
    FAIL();
  } catch (const std::invalid_argument& e) {
    EXPECT_NE(std::string(e.what()).find("expert.head_dim 4 differs from text.head_dim 8"), std::string::npos) << e.what();
  }
}

// The overhead bench's measurement on the tiny config: GUARD's chunk is the plain chunk,
// and the analytic FLOP ratio exceeds 1 (saliency backward + probe on top).
TEST(Pi0Model, OverheadTimingKeepsTheChunk) {
  Pi0Config c = Pi0Config::tiny();
  Pi0 policy(c, 5);
  const auto inputs = random_pi0_inputs(c, 3, 6);
  const auto t = time_pi0_generation(policy, inputs, ProbeConfig{}, 1, 7);
  EXPECT_LT(t.chunk_max_abs_diff, 1e-5);
  EXPECT_GT(t.plain_ms, 0);
  EXPECT_GT(t.guard_ms, 0);
  EXPECT_GT(t.flop_ratio, 1.0);
  EXPECT_EQ(t.flops.prefix_positions, c.prefix_positions());
  EXPECT_GT(pi0_memory_estimate(Pi0Config::pi0_base(3)), 4 * pi0_parameter_count(Pi0Config::pi0_base(3)).total());
}
