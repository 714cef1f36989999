// Rollouts as detector input (the (T, F) stream, calibration flags), targets
// (from_first_lse), window sampling, normalisation, splits.
#include <gtest/gtest.h>

#include <cmath>
#include <numeric>

#include "guard/core/rollout_features.h"
#include "guard/detect/feature_layout.h"
#include "guard/detect/normalization.h"
#include "guard/detect/targets.h"
#include "guard/detect/windows.h"

namespace guard {
namespace {

const std::string kStream = streams::kGuard;
const FeatureLayout kLayout;

// A rollout of T steps whose "guard" stream has F = 7, with b_t = 1 at the listed steps and
// c_t = 1 for t < n_cal (also as its calib flags).
RolloutFeatures make(const std::string& id, std::size_t T, bool failed, std::vector<std::size_t> lse = {},
                     std::size_t n_cal = 0) {
  RolloutFeatures e;
  e.id = id;
  e.failed = failed;
  FeatureStream& x = e.streams[kStream];
  x.step_shape = {7};
  x.data.assign(T * 7, 0.0f);
  for (std::size_t t = 0; t < T; ++t) x.data[t * 7] = 1.0f + 0.01f * t;
  for (std::size_t t : lse) x.data[t * 7 + 6] = 1.0f;
  for (std::size_t t = 0; t < n_cal && t < T; ++t) x.data[t * 7 + 5] = 1.0f;
  calibration_from_feature(e, kStream, 5);
  return e;
}

// The features of rollout e (row-major (T, 7)).
std::vector<float>& x_of(RolloutFeatures& e) { return e.streams.at(kStream).data; }

TEST(FeatureLayout, ProblemsNameRolloutAndField) {
  auto e = make("ep7", 5, false);
  EXPECT_TRUE(feature_problems(e, kStream).empty());
  x_of(e)[8] = NAN;
  ASSERT_FALSE(feature_problems(e, kStream).empty());
  EXPECT_NE(feature_problems(e, kStream)[0].find("rollout 'ep7', stream \"guard\""), std::string::npos)
      << feature_problems(e, kStream)[0];
  EXPECT_NE(feature_problems(e, kStream)[0].find("t=1"), std::string::npos);
  e = make("ep8", 5, false);
  e.calib[2] = 3;
  EXPECT_NE(feature_problems(e, kStream).at(0).find("field calib"), std::string::npos);
  e.calib.pop_back();
  EXPECT_FALSE(feature_problems(e, kStream).empty());
  EXPECT_FALSE(feature_problems(e, "embedding").empty());  // no such stream
  RolloutSet s;
  s.rollouts = {make("a", 3, false), make("a", 4, true)};
  EXPECT_THROW(s.validate(), std::invalid_argument);  // duplicate id
}

TEST(FeatureLayout, PostCalibrationStart) {
  EXPECT_EQ(post_calibration_start(make("a", 10, false, {}, 0), kStream, kLayout), 0u);
  EXPECT_EQ(post_calibration_start(make("a", 10, false, {}, 4), kStream, kLayout), 4u);
  auto e = make("a", 10, false);
  e.calib[6] = 1;  // t^0 = 1 + max{t : c_t = 1}
  EXPECT_EQ(post_calibration_start(e, kStream, kLayout), 7u);
  EXPECT_EQ(post_calibration_start(make("a", 3, false, {}, 3), kStream, kLayout), 3u);
  // without recorded flags, c_t comes from the layout's column (or none without one)
  auto f = make("b", 10, false, {}, 4);
  f.calib.clear();
  EXPECT_EQ(calibration_flags(f, kStream, kLayout), (std::vector<std::uint8_t>{1, 1, 1, 1, 0, 0, 0, 0, 0, 0}));
  EXPECT_EQ(post_calibration_start(f, kStream, kLayout), 4u);
  FeatureLayout none;
  none.calibration_index = -1;
  EXPECT_EQ(post_calibration_start(f, kStream, none), 0u);
}

TEST(Targets, FromFirstLse) {
  TargetConfig cfg;
  const auto fail = from_first_lse(make("f", 8, true, {3, 5}), kStream, cfg);
  EXPECT_EQ(fail.t_lse, 3);
  EXPECT_EQ(fail.y, (std::vector<float>{0, 0, 0, 1, 1, 1, 1, 1}));
  // LSE events in a success do not matter
  const auto ok = from_first_lse(make("s", 6, false, {1, 2}), kStream, cfg);
  EXPECT_EQ(ok.y, std::vector<float>(6, 0.0f));
  EXPECT_EQ(ok.t_lse, -1);
  // failure without an LSE follows the rule
  const auto e = make("n", 4, true);
  EXPECT_EQ(from_first_lse(e, kStream, cfg).y, std::vector<float>(4, 1.0f));
  EXPECT_TRUE(from_first_lse(e, kStream, cfg).no_lse_failure);
  cfg.no_lse = NoLseRule::kLastStep;
  EXPECT_EQ(from_first_lse(e, kStream, cfg).y, (std::vector<float>{0, 0, 0, 1}));
  cfg.no_lse = NoLseRule::kExclude;
  EXPECT_TRUE(from_first_lse(e, kStream, cfg).y.empty());
  RolloutSet s;
  s.rollouts = {make("a", 5, true, {2}), make("b", 5, true), make("c", 5, false)};
  const auto st = from_first_lse(s, kStream, cfg);
  EXPECT_EQ(st.n_failures, 2u);
  EXPECT_EQ(st.n_no_lse_failures, 1u);
  EXPECT_EQ(st.n_excluded, 1u);
  // the LSE index is configurable (here a different layout with b_t in column 0)
  cfg.lse_index = 0;
  EXPECT_EQ(from_first_lse(make("f", 3, true), kStream, cfg).t_lse, 0);
  cfg.lse_index = 7;
  EXPECT_THROW(from_first_lse(make("f", 3, true), kStream, cfg), std::invalid_argument);
  // a stream without b_t (-1): every failure takes the no-LSE rule, successes stay 0
  cfg.lse_index = -1;
  cfg.no_lse = NoLseRule::kAllPositive;
  EXPECT_EQ(from_first_lse(make("g", 3, true, {1}), kStream, cfg).y, (std::vector<float>{1, 1, 1}));
  EXPECT_TRUE(from_first_lse(make("g", 3, true, {1}), kStream, cfg).no_lse_failure);
  EXPECT_EQ(from_first_lse(make("h", 3, false), kStream, cfg).y, (std::vector<float>{0, 0, 0}));
  cfg.lse_index = -2;
  EXPECT_THROW(from_first_lse(make("f", 3, true), kStream, cfg), std::invalid_argument);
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
  RolloutSet s;
  s.rollouts = {make("a", 2, false), make("b", 2, false), make("c", 3, false)};
  x_of(s.rollouts[0])[1] = 1.0f;   // feature 1 of a: {1, 0}
  x_of(s.rollouts[1])[1] = 3.0f;   // feature 1 of b: {3, 0}
  x_of(s.rollouts[2])[1] = 100.f;  // not in the split
  const auto n = FeatureNormalizer::fit(s, {0, 1}, kStream);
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
  EXPECT_THROW(FeatureNormalizer::fit(s, {}, kStream), std::invalid_argument);
  x_of(s.rollouts[0])[0] = NAN;
  EXPECT_THROW(FeatureNormalizer::fit(s, {0}, kStream), std::invalid_argument);
}

TEST(Split, StratifiedDeterministicDisjoint) {
  RolloutSet s;
  for (int i = 0; i < 30; ++i) s.rollouts.push_back(make("e" + std::to_string(i), 3, i % 3 == 0));
  std::vector<std::size_t> all(30);
  std::iota(all.begin(), all.end(), 0);
  const auto [a, b] = stratified_split(s, all, 0.2, 9);
  const auto [a2, b2] = stratified_split(s, all, 0.2, 9);
  EXPECT_EQ(a, a2);
  EXPECT_EQ(b, b2);
  EXPECT_EQ(a.size() + b.size(), 30u);
  int fail_b = 0;
  for (auto i : b) fail_b += s.rollouts[i].failed;
  EXPECT_EQ(fail_b, 2);                 // 20% of 10 failures
  EXPECT_EQ(b.size(), 2u + 4u);         // + 20% of 20 successes
  for (auto i : a) EXPECT_EQ(std::count(b.begin(), b.end(), i), 0);
  const auto [c, d] = stratified_split(s, all, 0.2, 10);
  EXPECT_NE(b, d);
}

TEST(Split, SubsetAndTasks) {
  RolloutSet s;
  for (int i = 0; i < 6; ++i) {
    s.rollouts.push_back(make("e" + std::to_string(i), 3, i % 2 == 1));
    s.rollouts.back().task_id = i % 3;
  }
  EXPECT_EQ(s.indices_of_tasks({0, 2}), (std::vector<std::size_t>{0, 2, 3, 5}));
  const RolloutSet sub = s.subset({4, 1});
  ASSERT_EQ(sub.size(), 2u);
  EXPECT_EQ(sub.rollouts[0].id, "e4");
  EXPECT_EQ(sub.rollouts[1].id, "e1");
  EXPECT_EQ(sub.labels(), (std::vector<int>{0, 1}));
  EXPECT_EQ(sub.rollouts[0].streams.at(kStream).data, s.rollouts[4].streams.at(kStream).data);
  EXPECT_THROW(s.subset({6}), std::out_of_range);
}

}  // namespace
}  // namespace guard
