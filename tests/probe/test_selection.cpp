#include <gtest/gtest.h>
#include <torch/torch.h>

#include <algorithm>
#include <cmath>
#include <numeric>
#include <set>

#include "guard/probe/selection.h"
#include "probe_fixtures.h"

using guard::SelectionMode;

TEST(Selection, SizeIsCeilOfRhoTimesCount) {
  EXPECT_EQ(guard::selection_size(0.1, 50), 5);
  EXPECT_EQ(guard::selection_size(0.1, 64), 7);    // 6.4 -> 7
  EXPECT_EQ(guard::selection_size(0.1, 30), 3);    // 3.0000000000000004 must not become 4
  EXPECT_EQ(guard::selection_size(0.3, 7), 3);     // 2.1 -> 3
  EXPECT_EQ(guard::selection_size(0.5, 48), 24);
  EXPECT_EQ(guard::selection_size(0.1, 3), 1);
  EXPECT_EQ(guard::selection_size(1.0, 17), 17);
  EXPECT_EQ(guard::selection_size(0.1, 0), 0);
  EXPECT_EQ(guard::selection_size(0.1, 128), 13);  // 12.8 -> 13
}

TEST(Selection, TopAndLeastFollowSaliencyWithStableTies) {
  auto g = torch::tensor({0.5, 3.0, 1.0, 3.0, 0.1, 2.0, 9.0}, torch::kFloat);
  std::vector<std::int64_t> cand = {0, 1, 2, 3, 4, 5};  // position 6 is another modality
  auto top = guard::select_positions(g, cand, 0.5, SelectionMode::kTop, nullptr);
  EXPECT_EQ(top, (std::vector<std::int64_t>{1, 3, 5}));  // tie 1/3 broken by position
  auto least = guard::select_positions(g, cand, 0.5, SelectionMode::kLeast, nullptr);
  EXPECT_EQ(least, (std::vector<std::int64_t>{4, 0, 2}));
  auto one = guard::select_positions(g, cand, 0.01, SelectionMode::kTop, nullptr);
  EXPECT_EQ(one, std::vector<std::int64_t>{1});
}

TEST(Selection, TopMaximisesSaliencyMassAmongAllSubsets) {
  // Property 2 of the appendix, by brute force over all 4-subsets of 9.
  auto g = torch::rand({9}, at::detail::createCPUGenerator(5));
  std::vector<std::int64_t> cand(9);
  std::iota(cand.begin(), cand.end(), 0);
  auto top = guard::select_positions(g, cand, 4.0 / 9.0, SelectionMode::kTop, nullptr);
  ASSERT_EQ(top.size(), 4u);
  double best = 0, mass = 0;
  for (auto i : top) mass += g[i].item<double>();
  for (int m = 0; m < (1 << 9); ++m) {
    if (__builtin_popcount(m) != 4) continue;
    double s = 0;
    for (int i = 0; i < 9; ++i)
      if (m & (1 << i)) s += g[i].item<double>();
    best = std::max(best, s);
  }
  EXPECT_NEAR(mass, best, 1e-6);
}

TEST(Selection, RandomIsSeededUniformAndWithoutRepeats) {
  auto g = torch::zeros({20});
  std::vector<std::int64_t> cand;
  for (int i = 0; i < 20; i += 2) cand.push_back(i);  // 10 candidates
  std::mt19937_64 a(7), b(7), c(8);
  auto sa = guard::select_positions(g, cand, 0.3, SelectionMode::kRandom, &a);
  auto sb = guard::select_positions(g, cand, 0.3, SelectionMode::kRandom, &b);
  auto sc = guard::select_positions(g, cand, 0.3, SelectionMode::kRandom, &c);
  EXPECT_EQ(sa, sb);
  ASSERT_EQ(sa.size(), 3u);
  EXPECT_EQ(std::set<std::int64_t>(sa.begin(), sa.end()).size(), 3u);
  for (auto i : sa) EXPECT_TRUE(std::find(cand.begin(), cand.end(), i) != cand.end());
  EXPECT_THROW(guard::select_positions(g, cand, 0.3, SelectionMode::kRandom, nullptr), std::invalid_argument);
  // Each candidate is drawn with probability k/n = 0.3: over 4000 draws the
  // count is 1200 +- 29 (binomial sd); allow 5 sd.
  std::vector<int> counts(20, 0);
  std::mt19937_64 rng(123);
  for (int r = 0; r < 4000; ++r)
    for (auto i : guard::select_positions(g, cand, 0.3, SelectionMode::kRandom, &rng)) ++counts[i];
  const double sd = std::sqrt(4000 * 0.3 * 0.7);
  for (auto i : cand) EXPECT_NEAR(counts[i], 1200, 5 * sd) << "candidate " << i;
  (void)sc;
}

TEST(Selection, BothModalitiesAreSelectedSeparately) {
  auto cache = guard::testing::random_cache({}, 1);  // 12 visual, 6 language, state, 2 padding
  auto g = torch::zeros({cache.n_positions()});
  g[14] = 100.0;  // a very salient language token must not crowd out the visual ones
  g[3] = 1.0;
  g[18] = 1000.0;  // the state token is never a candidate
  guard::ProbeConfig cfg;
  cfg.rho_vis = 0.25;
  cfg.rho_lang = 0.5;
  auto sel = guard::select_salient(g, cache, cfg, nullptr);
  ASSERT_EQ(sel.visual.size(), 3u);
  ASSERT_EQ(sel.language.size(), 3u);
  EXPECT_EQ(sel.visual[0], 3);
  EXPECT_EQ(sel.language[0], 14);
  for (auto i : sel.visual) EXPECT_LT(i, 12);
  for (auto i : sel.language) EXPECT_TRUE(i >= 12 && i < 18);
}

TEST(Selection, EmptyModalityIsAClearError) {
  guard::testing::CacheLayout l;
  l.n_language = 0;
  auto cache = guard::testing::random_cache(l, 1);
  try {
    guard::select_salient(torch::zeros({cache.n_positions()}), cache, guard::ProbeConfig{}, nullptr);
    FAIL();
  } catch (const std::invalid_argument& e) {
    EXPECT_NE(std::string(e.what()).find("no language positions"), std::string::npos);
  }
}
