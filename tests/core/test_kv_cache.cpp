#include <gtest/gtest.h>
#include <torch/torch.h>

#include <cmath>

#include "guard/core/kv_cache.h"
#include "probe_fixtures.h"

using guard::KVCache;
using guard::TokenKind;

namespace {

bool has_problem(const KVCache& c, const std::string& needle) {
  for (const auto& p : c.problems())
    if (p.find(needle) != std::string::npos) return true;
  return false;
}

}  // namespace

TEST(KVCache, ValidCacheHasNoProblemsAndReportsDims) {
  auto c = guard::testing::random_cache({}, 1);
  EXPECT_TRUE(c.problems().empty());
  EXPECT_EQ(c.n_layers(), 2);
  EXPECT_EQ(c.batch(), 1);
  EXPECT_EQ(c.n_kv_heads(), 2);
  EXPECT_EQ(c.head_dim(), 5);
  EXPECT_EQ(c.n_positions(), 12 + 6 + 1 + 2);
  EXPECT_NO_THROW(c.validate());
}

TEST(KVCache, ModalitySetsAndAttendMask) {
  auto c = guard::testing::random_cache({}, 1);
  auto vis = c.positions(TokenKind::kVisual);
  auto lang = c.positions(TokenKind::kLanguage);
  ASSERT_EQ(vis.size(), 12u);
  ASSERT_EQ(lang.size(), 6u);
  EXPECT_EQ(vis.front(), 0);
  EXPECT_EQ(lang.front(), 12);
  EXPECT_EQ(c.positions(TokenKind::kOther), std::vector<std::int64_t>{18});
  auto mask = c.attend_mask();
  EXPECT_EQ(mask.sum().item<int64_t>(), 19);
  EXPECT_FALSE(mask[19].item<bool>());
  EXPECT_FALSE(mask[20].item<bool>());
}

TEST(KVCache, ShapeMismatchIsNamed) {
  auto c = guard::testing::random_cache({}, 1);
  c.values[1] = torch::randn({1, 3, c.n_positions(), 5});
  ASSERT_TRUE(has_problem(c, "values[1]"));
  try {
    c.validate();
    FAIL() << "expected an error";
  } catch (const std::invalid_argument& e) {
    EXPECT_NE(std::string(e.what()).find("values[1] has shape [1, 3, 21, 5]"), std::string::npos) << e.what();
  }
}

TEST(KVCache, LabelCountMismatchAndRankAreNamed) {
  auto c = guard::testing::random_cache({}, 1);
  c.kinds.pop_back();
  EXPECT_TRUE(has_problem(c, "21 positions but 20 position labels"));
  auto d = guard::testing::random_cache({}, 1);
  d.keys[0] = torch::randn({2, 21, 5});
  EXPECT_TRUE(has_problem(d, "keys[0] has shape [2, 21, 5], expected [B, H_kv, N, D]"));
  KVCache empty;
  EXPECT_TRUE(has_problem(empty, "no layers"));
  auto e = guard::testing::random_cache({}, 1);
  e.values.pop_back();
  EXPECT_TRUE(has_problem(e, "2 key layers but 1 value layers"));
}

TEST(KVCache, NonFiniteEntriesAreReported) {
  auto c = guard::testing::random_cache({}, 1);
  c.keys[1][0][1][3][2] = std::nan("");
  c.keys[1][0][0][4][0] = INFINITY;
  EXPECT_FALSE(c.all_finite());
  EXPECT_TRUE(has_problem(c, "keys[1] contains 2 non-finite"));
  EXPECT_TRUE(c.problems(/*check_finite=*/false).empty());
  EXPECT_THROW(c.validate(), std::invalid_argument);
}

TEST(KVCache, WrongDtypeIsNamed) {
  guard::testing::CacheLayout l;
  l.dtype = at::kDouble;
  auto c = guard::testing::random_cache(l, 1);
  EXPECT_TRUE(has_problem(c, "keys[0] has dtype Double, expected float32"));
}

TEST(KVCache, CopiesAreIndependentAndLeavesRequireGrad) {
  auto c = guard::testing::random_cache({}, 3);
  auto d = c.clone();
  d.keys[0].fill_(0);
  EXPECT_GT(c.keys[0].abs().sum().item<double>(), 0.0);
  auto leaves = c.detached_leaves();
  for (auto& k : leaves.keys) EXPECT_TRUE(k.requires_grad() && k.is_leaf());
  EXPECT_TRUE(torch::equal(leaves.values[1].detach(), c.values[1]));
  auto r = c.repeat_batch(4);
  EXPECT_EQ(r.batch(), 4);
  EXPECT_TRUE(torch::equal(r.keys[1][3], c.keys[1][0]));
  EXPECT_TRUE(torch::equal(r.select_batch(2).values[0], c.values[0]));
  EXPECT_THROW(r.repeat_batch(2), std::invalid_argument);
}

TEST(KVCache, TileBatchStacksWholeBatchCopiesAndPassesGradients) {
  auto c = guard::testing::random_cache({}, 3).detached_leaves();  // batch 1, leaves
  ASSERT_EQ(c.batch(), 1);
  auto two = c.repeat_batch(2);
  two.keys[0] = two.keys[0] + torch::arange(2).view({2, 1, 1, 1});  // tell the two samples apart
  const auto t = two.tile_batch(3);
  ASSERT_EQ(t.batch(), 6);
  EXPECT_EQ(t.kinds, c.kinds);
  for (std::int64_t m = 0; m < 3; ++m)
    for (std::int64_t b = 0; b < 2; ++b) EXPECT_TRUE(torch::equal(t.keys[0][m * 2 + b], two.keys[0][b]));
  EXPECT_EQ(c.tile_batch(1).keys[0].data_ptr(), c.keys[0].data_ptr());  // n = 1 shares the tensors
  // each of the 2 x 3 rows sends its gradient to the one original row
  t.values[1].sum().backward();
  EXPECT_TRUE(torch::allclose(c.values[1].grad(), torch::full_like(c.values[1], 6.0)));
  EXPECT_THROW(c.tile_batch(0), std::invalid_argument);
}
