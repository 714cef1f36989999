#include <gtest/gtest.h>
#include <torch/torch.h>

#include "guard/probe/ablation.h"
#include "probe_fixtures.h"

using guard::TokenKind;

TEST(Ablation, ModalityMeanIsThePerLayerPerHeadMean) {
  auto cache = guard::testing::random_cache({}, 3);
  auto vis = cache.positions(TokenKind::kVisual);
  auto m = guard::modality_mean(cache, vis);
  ASSERT_EQ(m.keys.size(), 2u);
  for (int l = 0; l < 2; ++l) {
    for (int h = 0; h < 2; ++h) {
      for (int d = 0; d < 5; ++d) {
        double sk = 0, sv = 0;
        for (auto i : vis) {
          sk += cache.keys[l][0][h][i][d].item<double>();
          sv += cache.values[l][0][h][i][d].item<double>();
        }
        EXPECT_NEAR(m.keys[l][0][h][0][d].item<double>(), sk / vis.size(), 1e-6);
        EXPECT_NEAR(m.values[l][0][h][0][d].item<double>(), sv / vis.size(), 1e-6);
      }
    }
  }
  EXPECT_THROW(guard::modality_mean(cache, {}), std::invalid_argument);
}

TEST(Ablation, MeanIsTheLeastSquaresConstant) {
  // Property 3: J(c) = sum ||z_i - c||^2 is minimal at the mean.
  auto cache = guard::testing::random_cache({}, 4);
  auto lang = cache.positions(TokenKind::kLanguage);
  auto m = guard::modality_mean(cache, lang);
  auto z = cache.keys[1][0].index_select(1, torch::tensor(lang));  // (H, n, D)
  auto J = [&](const at::Tensor& c) { return (z - c).pow(2).sum().item<double>(); };
  const double j0 = J(m.keys[1][0]);
  auto gen = at::detail::createCPUGenerator(9);
  for (int r = 0; r < 20; ++r) EXPECT_GT(J(m.keys[1][0] + 0.05 * torch::randn({2, 1, 5}, gen)), j0);
}

TEST(Ablation, MeanAblateReplacesOnlyTheTargets) {
  auto cache = guard::testing::random_cache({}, 5);
  auto vis = cache.positions(TokenKind::kVisual);
  auto m = guard::modality_mean(cache, vis);
  auto out = guard::mean_ablate(cache, {2, 7}, m);
  for (int l = 0; l < 2; ++l) {
    for (std::int64_t i = 0; i < cache.n_positions(); ++i) {
      const bool target = i == 2 || i == 7;
      auto k = out.keys[l].select(2, i), v = out.values[l].select(2, i);
      if (target) {
        EXPECT_TRUE(torch::allclose(k, m.keys[l].select(2, 0)));
        EXPECT_TRUE(torch::allclose(v, m.values[l].select(2, 0)));
      } else {
        EXPECT_TRUE(torch::equal(k, cache.keys[l].select(2, i)));
        EXPECT_TRUE(torch::equal(v, cache.values[l].select(2, i)));
      }
    }
  }
  // The state token and padding are never ablated.
  EXPECT_THROW(guard::mean_ablate(cache, {18}, m), std::invalid_argument);
  EXPECT_THROW(guard::mean_ablate(cache, {20}, m), std::invalid_argument);
}

TEST(Ablation, CounterfactualBatchHoldsTheFourVariants) {
  auto cache = guard::testing::random_cache({}, 6);
  guard::Selection sel{{1, 4, 9}, {13, 16}};
  auto b4 = guard::counterfactual_batch(cache, sel);
  ASSERT_EQ(b4.batch(), 4);
  auto mv = guard::modality_mean(cache, cache.positions(TokenKind::kVisual));
  auto ml = guard::modality_mean(cache, cache.positions(TokenKind::kLanguage));
  auto minus_vis = guard::mean_ablate(cache, sel.visual, mv);
  auto minus_lang = guard::mean_ablate(cache, sel.language, ml);
  auto minus_both = guard::mean_ablate(minus_vis, sel.language, ml);
  for (int l = 0; l < 2; ++l) {
    EXPECT_TRUE(torch::equal(b4.keys[l][guard::kOriginal], cache.keys[l][0]));
    EXPECT_TRUE(torch::allclose(b4.keys[l][guard::kMinusVisual], minus_vis.keys[l][0]));
    EXPECT_TRUE(torch::allclose(b4.values[l][guard::kMinusLanguage], minus_lang.values[l][0]));
    EXPECT_TRUE(torch::allclose(b4.keys[l][guard::kMinusBoth], minus_both.keys[l][0]));
    EXPECT_TRUE(torch::allclose(b4.values[l][guard::kMinusBoth], minus_both.values[l][0]));
    // state and padding identical in every variant
    for (int b = 0; b < 4; ++b)
      for (std::int64_t i : {18, 19, 20})
        EXPECT_TRUE(torch::equal(b4.values[l][b].select(1, i), cache.values[l][0].select(1, i)));
  }
  // The input is untouched.
  EXPECT_TRUE(torch::equal(b4.keys[0][0], cache.keys[0][0]));
}
