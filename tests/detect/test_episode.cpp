// Episodes, targets (from_first_lse), window sampling, normalisation, splits.
#include <gtest/gtest.h>

#include <cmath>
#include <numeric>

#include "guard/detect/episode.h"
#include "guard/detect/normalization.h"
#include "guard/detect/targets.h"
#include "guard/detect/windows.h"

namespace guard {
namespace {

// An episode of T steps, F = 7, with b_t = 1 at the listed steps and c_t = 1 for t < n_cal.
Episode make(const std::string& id, std::size_t T, bool failed, std::vector<std::size_t> lse = {},
             std::size_t n_cal = 0) {
  Episode e;
  e.id = id;
  e.failed = failed;
  e.n_features = 7;
  e.x.assign(T * 7, 0.0f);
  for (std::size_t t = 0; t < T; ++t) e.x[t * 7] = 1.0f + 0.01f * t;
  for (std::size_t t : lse) e.x[t * 7 + 6] = 1.0f;
  for (std::size_t t = 0; t < n_cal && t < T; ++t) e.x[t * 7 + 5] = 1.0f;
  calibration_from_feature(e, 5);
  return e;
}

TEST(Episode, ProblemsNameEpisodeAndField) {
  auto e = make("ep7", 5, false);
  EXPECT_TRUE(e.problems().empty());
  e.x[8] = NAN;
  ASSERT_FALSE(e.problems().empty());
  EXPECT_NE(e.problems()[0].find("episode 'ep7', field x"), std::string::npos) << e.problems()[0];
  EXPECT_NE(e.problems()[0].find("t=1"), std::string::npos);
  e = make("ep8", 5, false);
  e.calib[2] = 3;
  EXPECT_NE(e.problems().at(0).find("field calib"), std::string::npos);
  e.calib.pop_back();
  EXPECT_FALSE(e.problems().empty());
  EpisodeSet s;
  s.episodes = {make("a", 3, false), make("a", 4, true)};
  EXPECT_THROW(s.validate(), std::invalid_argument);  // duplicate id
}

TEST(Episode, PostCalibrationStart) {
  EXPECT_EQ(post_calibration_start(make("a", 10, false, {}, 0)), 0u);
  EXPECT_EQ(post_calibration_start(make("a", 10, false, {}, 4)), 4u);
  auto e = make("a", 10, false);
  e.calib[6] = 1;  // t^0 = 1 + max{t : c_t = 1}
  EXPECT_EQ(post_calibration_start(e), 7u);
  EXPECT_EQ(post_calibration_start(make("a", 3, false, {}, 3)), 3u);
}

TEST(Targets, FromFirstLse) {
  TargetConfig cfg;
  const auto fail = from_first_lse(make("f", 8, true, {3, 5}), cfg);
  EXPECT_EQ(fail.t_lse, 3);
  EXPECT_EQ(fail.y, (std::vector<float>{0, 0, 0, 1, 1, 1, 1, 1}));
  // LSE events in a success do not matter
  const auto ok = from_first_lse(make("s", 6, false, {1, 2}), cfg);
  EXPECT_EQ(ok.y, std::vector<float>(6, 0.0f));
  EXPECT_EQ(ok.t_lse, -1);
  // failure without an LSE follows the rule
  const auto e = make("n", 4, true);
  EXPECT_EQ(from_first_lse(e, cfg).y, std::vector<float>(4, 1.0f));
  EXPECT_TRUE(from_first_lse(e, cfg).no_lse_failure);
  cfg.no_lse = NoLseRule::kLastStep;
  EXPECT_EQ(from_first_lse(e, cfg).y, (std::vector<float>{0, 0, 0, 1}));
  cfg.no_lse = NoLseRule::kExclude;
  EXPECT_TRUE(from_first_lse(e, cfg).y.empty());
  EpisodeSet s;
  s.episodes = {make("a", 5, true, {2}), make("b", 5, true), make("c", 5, false)};
  const auto st = from_first_lse(s, cfg);
  EXPECT_EQ(st.n_failures, 2u);
  EXPECT_EQ(st.n_no_lse_failures, 1u);
  EXPECT_EQ(st.n_excluded, 1u);
  // the LSE index is configurable (here a different layout with b_t in column 0)
  cfg.lse_index = 0;
  EXPECT_EQ(from_first_lse(make("f", 3, true), cfg).t_lse, 0);
  cfg.lse_index = 7;
  EXPECT_THROW(from_first_lse(make("f", 3, true), cfg), std::invalid_argument);
  // a stream without b_t (-1): every failure takes the no-LSE rule, successes stay 0
  cfg.lse_index = -1;
  cfg.no_lse = NoLseRule::kAllPositive;
  EXPECT_EQ(from_first_lse(make("g", 3, true, {1}), cfg).y, (std::vector<float>{1, 1, 1}));
  EXPECT_TRUE(from_first_lse(make("g", 3, true, {1}), cfg).no_lse_failure);
  EXPECT_EQ(from_first_lse(make("h", 3, false), cfg).y, (std::vector<float>{0, 0, 0}));
  cfg.lse_index = -2;
  EXPECT_THROW(from_first_lse(make("f", 3, true), cfg), std::invalid_argument);
  EXPECT_EQ(parse_no_lse_rule(to_string(NoLseRule::kLastStep)), NoLseRule::kLastStep);
  EXPECT_THROW(parse_no_lse_rule("sometimes"), std::invalid_argument);
}

TEST(Windows, UniformStarts) {
  EXPECT_EQ(uniform_window_starts(100, 20, 5), (std::vector<std::size_t>{0, 20, 40, 60, 80}));
  EXPECT_EQ(uniform_window_starts(20, 20, 3), (std::vector<std::size_t>{0, 0, 0}));
  EXPECT_EQ(uniform_window_starts(30, 10, 1), (std::vector<std::size_t>{10}));
  // first window at 0, last window ends at T
  const auto s = uniform_window_starts(57, 20, 8);
  EXPECT_EQ(s.front(), 0u);
  EXPECT_EQ(s.back(), 37u);
  for (std::size_t k = 1; k < s.size(); ++k) EXPECT_GE(s[k], s[k - 1]);
  EXPECT_THROW(uniform_window_starts(5, 10, 2), std::invalid_argument);
}

TEST(Windows, ShortEpisodesAreHandledExplicitly) {
  WindowConfig cfg;
  cfg.length = 10;
  cfg.per_episode = 3;
  std::size_t n_short = 0;
  auto w = sample_windows({25, 4, 0, 10}, cfg, &n_short);
  EXPECT_EQ(n_short, 1u);
  ASSERT_EQ(w.size(), 3u + 1u + 3u);
  EXPECT_EQ(w[3].episode, 1u);
  EXPECT_EQ(w[3].length, 4u);  // whole short episode
  EXPECT_EQ(w[3].start, 0u);
  cfg.short_episodes = ShortEpisodeRule::kSkip;
  w = sample_windows({25, 4}, cfg, &n_short);
  EXPECT_EQ(w.size(), 3u);
  EXPECT_EQ(n_short, 1u);
  cfg.length = 0;
  EXPECT_THROW(sample_windows({5}, cfg), std::invalid_argument);
}

TEST(Normalizer, FitsOnTheGivenSplitOnly) {
  EpisodeSet s;
  s.episodes = {make("a", 2, false), make("b", 2, false), make("c", 3, false)};
  s.episodes[0].x[1] = 1.0f;   // feature 1 of a: {1, 0}
  s.episodes[1].x[1] = 3.0f;   // feature 1 of b: {3, 0}
  s.episodes[2].x[1] = 100.f;  // not in the split
  const auto n = FeatureNormalizer::fit(s, {0, 1});
  // feature 1 over {1, 0, 3, 0}: mean 1, population std sqrt(((0)+1+4+1)/4)
  EXPECT_NEAR(n.mean[1], 1.0, 1e-6);
  EXPECT_NEAR(n.scale[1], std::sqrt(6.0 / 4.0), 1e-6);
  // feature 0 over {1.00, 1.01, 1.00, 1.01}
  EXPECT_NEAR(n.mean[0], 1.005, 1e-6);
  EXPECT_NEAR(n.scale[0], 0.005, 1e-6);
  // constant feature -> scale 1
  EXPECT_EQ(n.scale[3], 1.0f);
  float x[7] = {1.005f, 1.0f, 0, 0, 0, 0, NAN};
  EXPECT_EQ(n.apply(x), 1);
  EXPECT_NEAR(x[0], 0.0, 1e-4);
  EXPECT_EQ(x[6], 0.0f);  // non-finite -> training mean
  EXPECT_THROW(FeatureNormalizer::fit(s, {}), std::invalid_argument);
  s.episodes[0].x[0] = NAN;
  EXPECT_THROW(FeatureNormalizer::fit(s, {0}), std::invalid_argument);
}

TEST(Split, StratifiedDeterministicDisjoint) {
  EpisodeSet s;
  for (int i = 0; i < 30; ++i) s.episodes.push_back(make("e" + std::to_string(i), 3, i % 3 == 0));
  std::vector<std::size_t> all(30);
  std::iota(all.begin(), all.end(), 0);
  const auto [a, b] = stratified_split(s, all, 0.2, 9);
  const auto [a2, b2] = stratified_split(s, all, 0.2, 9);
  EXPECT_EQ(a, a2);
  EXPECT_EQ(b, b2);
  EXPECT_EQ(a.size() + b.size(), 30u);
  int fail_b = 0;
  for (auto i : b) fail_b += s.episodes[i].failed;
  EXPECT_EQ(fail_b, 2);                 // 20% of 10 failures
  EXPECT_EQ(b.size(), 2u + 4u);         // + 20% of 20 successes
  for (auto i : a) EXPECT_EQ(std::count(b.begin(), b.end(), i), 0);
  const auto [c, d] = stratified_split(s, all, 0.2, 10);
  EXPECT_NE(b, d);
}

}  // namespace
}  // namespace guard
