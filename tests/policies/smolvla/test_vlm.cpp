// Tests of the SmolVLA VLM prefix: layout labels, mask semantics (state token
// invisible to image/language, padding excluded), position ids, shapes.
#include <gtest/gtest.h>
#include <torch/torch.h>

#include "guard/policies/smolvla/policy.h"
#include "policies/smolvla/fixtures.h"

using guard::TokenKind;
using namespace guard::smolvla;

namespace {
double max_abs_diff(const torch::Tensor& a, const torch::Tensor& b) { return (a - b).abs().max().item<double>(); }
}  // namespace

TEST(SmolvlaVlm, RealDimensionsAreSmolvlm2) {
  PrefixConfig c;
  EXPECT_TRUE(c.problems().empty());
  EXPECT_EQ(c.vision.n_patches(), 1024);
  EXPECT_EQ(c.vision.tokens_per_camera(), 64);
  EXPECT_TRUE(SmolVLAConfig::smolvla_base(3).problems().empty());
  auto bad = SmolVLAConfig::tiny();
  bad.expert.n_layers = 3;
  bad.prefix.vision.patch_size = 7;
  EXPECT_EQ(bad.problems().size(), 2u);
}

TEST(SmolvlaVlm, MaskAndPositionsFollowTheLayout) {
  using K = TokenKind;
  const std::vector<K> kinds{K::kPadding, K::kVisual, K::kLanguage, K::kPadding, K::kOther};
  auto m = VlmPrefix::attention_mask(kinds);
  auto a = m.accessor<bool, 2>();
  // rows: who attends; columns: attended.
  const bool expect[5][5] = {{0, 0, 0, 0, 0}, {0, 1, 1, 0, 0}, {0, 1, 1, 0, 0}, {0, 0, 0, 0, 0}, {0, 1, 1, 0, 1}};
  for (int i = 0; i < 5; ++i)
    for (int j = 0; j < 5; ++j) EXPECT_EQ(a[i][j], expect[i][j]) << i << "," << j;
  auto p = VlmPrefix::position_ids(kinds);
  EXPECT_EQ(std::vector<std::int64_t>(p.data_ptr<std::int64_t>(), p.data_ptr<std::int64_t>() + 5),
            (std::vector<std::int64_t>{-1, 0, 1, 1, 2}));
}

TEST(SmolvlaVlm, CacheLabelsAndShapes) {
  const auto c = SmolVLAConfig::tiny();
  SmolVLA policy(c, 1);
  auto in = smolvla_test::tiny_inputs(c, 2, 5, 10);
  in.camera_present = {true, false};
  auto out = policy.encode(in);
  const auto T = c.prefix.vision.tokens_per_camera();
  const auto N = 2 * T + c.tokenizer_max_length + 1;
  ASSERT_EQ(out.cache.n_positions(), N);
  EXPECT_TRUE(out.cache.problems().empty());
  EXPECT_EQ(out.cache.n_layers(), c.prefix.text.n_layers);
  EXPECT_EQ(out.cache.keys[0].sizes(), (std::vector<std::int64_t>{2, c.prefix.text.n_kv_heads, N, c.prefix.text.head_dim}));
  EXPECT_EQ(out.cache.positions(TokenKind::kVisual).size(), static_cast<std::size_t>(T));  // camera 2 absent
  EXPECT_EQ(out.cache.positions(TokenKind::kLanguage).size(), 5u);
  EXPECT_EQ(out.cache.positions(TokenKind::kOther), (std::vector<std::int64_t>{N - 1}));
  EXPECT_EQ(out.cache.kinds[T], TokenKind::kPadding);
  EXPECT_EQ(out.pooled.sizes(), (std::vector<std::int64_t>{2, c.prefix.text.width}));
  EXPECT_EQ(out.hidden.sizes(), (std::vector<std::int64_t>{2, N, c.prefix.text.width}));
}

TEST(SmolvlaVlm, StateTokenIsInvisibleToImageAndLanguage) {
  const auto c = SmolVLAConfig::tiny();
  SmolVLA policy(c, 2);
  auto in = smolvla_test::tiny_inputs(c, 1, 5, 20);
  auto a = policy.encode(in);
  auto in2 = in;
  in2.state = in.state + 1.0;
  auto b = policy.encode(in2);
  const auto N = a.cache.n_positions();
  auto vis = a.cache.positions(TokenKind::kVisual), lang = a.cache.positions(TokenKind::kLanguage);
  vis.insert(vis.end(), lang.begin(), lang.end());
  auto idx = torch::tensor(vis, torch::kLong);
  for (std::int64_t l = 0; l < a.cache.n_layers(); ++l) {
    // Image and language K/V never depend on the state (padding rows attend uniformly, as in LeRobot)...
    EXPECT_LT(max_abs_diff(a.cache.values[l].index_select(2, idx), b.cache.values[l].index_select(2, idx)), 1e-6) << l;
    EXPECT_LT(max_abs_diff(a.cache.keys[l].index_select(2, idx), b.cache.keys[l].index_select(2, idx)), 1e-6) << l;
    // ...while the state position's do.
    EXPECT_GT(max_abs_diff(a.cache.values[l].narrow(2, N - 1, 1), b.cache.values[l].narrow(2, N - 1, 1)), 1e-4) << l;
  }
  // An image change reaches language positions after the first layer (bidirectional), and the state.
  auto in3 = in;
  in3.images = in.images.flip({4});
  auto d = policy.encode(in3);
  const auto lang0 = 2 * c.prefix.vision.tokens_per_camera();
  EXPECT_LT(max_abs_diff(a.cache.values[0].narrow(2, lang0, 5), d.cache.values[0].narrow(2, lang0, 5)), 1e-6);
  EXPECT_GT(max_abs_diff(a.cache.values[1].narrow(2, lang0, 5), d.cache.values[1].narrow(2, lang0, 5)), 1e-4);
  EXPECT_GT(max_abs_diff(a.cache.values[1].narrow(2, N - 1, 1), d.cache.values[1].narrow(2, N - 1, 1)), 1e-4);
}

TEST(SmolvlaVlm, PaddingTokensChangeNothingValid) {
  const auto c = SmolVLAConfig::tiny();
  SmolVLA policy(c, 3);
  auto in = smolvla_test::tiny_inputs(c, 1, 4, 30);
  auto a = policy.encode(in);
  auto in2 = in;
  in2.tokens = in.tokens.clone();
  in2.tokens[0][6] = 33;  // a padding slot
  auto b = policy.encode(in2);
  for (auto n : a.cache.positions(TokenKind::kLanguage))
    EXPECT_LT(max_abs_diff(a.cache.values[3].select(2, n), b.cache.values[3].select(2, n)), 1e-6);
  EXPECT_LT(max_abs_diff(a.pooled, b.pooled), 1e-6);
}

TEST(SmolvlaVlm, EmbeddingPathIsDifferentiable) {
  const auto c = SmolVLAConfig::tiny();
  SmolVLA policy(c, 4);
  auto in = smolvla_test::tiny_inputs(c, 1, 5, 40);
  auto e = policy.prefix().embed(in);
  e.embeddings = e.embeddings.detach().requires_grad_(true);
  auto out = policy.prefix().run(e);
  auto noise = guard::gaussian_noise({1, c.expert.chunk_size, c.expert.max_action_dim}, 41);
  auto v = policy.expert().velocity(noise, torch::ones({1}), out.cache, nullptr);
  v.pow(2).sum().backward();
  auto g = e.embeddings.grad();
  ASSERT_TRUE(g.defined());
  EXPECT_GT(g.narrow(1, 0, 4).abs().sum().item<double>(), 0.0);  // visual
  const auto lang0 = 2 * c.prefix.vision.tokens_per_camera();
  EXPECT_GT(g.narrow(1, lang0, 5).abs().sum().item<double>(), 0.0);  // language
  EXPECT_EQ(g.narrow(1, lang0 + 5, c.tokenizer_max_length - 5).abs().sum().item<double>(), 0.0);  // padding
}

TEST(SmolvlaVlm, RejectsMisshapenInputs) {
  const auto c = SmolVLAConfig::tiny();
  SmolVLA policy(c, 5);
  auto in = smolvla_test::tiny_inputs(c, 1, 5, 50);
  auto bad = in;
  bad.images = in.images.narrow(3, 0, 16);
  EXPECT_THROW(policy.encode(bad), std::invalid_argument);
  bad = in;
  bad.state = in.state.narrow(1, 0, 3);
  EXPECT_THROW(policy.encode(bad), std::invalid_argument);
  bad = in;
  bad.tokens = in.tokens + 1000;
  EXPECT_THROW(policy.encode(bad), std::invalid_argument);
}
