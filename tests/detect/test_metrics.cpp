// ROC-AUC (hand cases with ties, brute-force pairwise reference), TPR/TNR/balanced
// accuracy, detection time on constructed curves, alpha sweep.
#include <gtest/gtest.h>

#include <cmath>
#include <random>

#include "guard/detect/metrics.h"

namespace guard {
namespace {

// Independent reference: P(score_pos > score_neg) + 1/2 P(tie) over all pairs.
double auc_pairwise(const std::vector<double>& s, const std::vector<int>& y) {
  double num = 0, pairs = 0;
  for (std::size_t i = 0; i < s.size(); ++i)
    for (std::size_t j = 0; j < s.size(); ++j)
      if (y[i] == 1 && y[j] == 0) {
        pairs += 1;
        num += s[i] > s[j] ? 1.0 : (s[i] == s[j] ? 0.5 : 0.0);
      }
  return num / pairs;
}

TEST(RocAuc, HandComputedCases) {
  // 3 of 4 positive-negative pairs ordered correctly
  EXPECT_DOUBLE_EQ(roc_auc({0.1, 0.4, 0.35, 0.8}, {0, 0, 1, 1}), 0.75);
  // all tied -> 1/2
  EXPECT_DOUBLE_EQ(roc_auc({0.5, 0.5, 0.5, 0.5}, {0, 1, 0, 1}), 0.5);
  // pos {0.3, 0.5}, neg {0.3, 0.1}: pairs 0.5 (tie) + 1 + 1 + 1 = 3.5 of 4
  EXPECT_DOUBLE_EQ(roc_auc({0.3, 0.5, 0.3, 0.1}, {1, 1, 0, 0}), 0.875);
  // perfectly inverted
  EXPECT_DOUBLE_EQ(roc_auc({0.9, 0.8, 0.1, 0.2}, {0, 0, 1, 1}), 0.0);
  // one positive tied with one of three negatives and above the other two: (1 + 1 + 0.5)/3
  EXPECT_DOUBLE_EQ(roc_auc({2.0, 1.0, 0.0, 2.0}, {1, 0, 0, 0}), 2.5 / 3.0);
}

TEST(RocAuc, MatchesBruteForceOnRandomDataWithTies) {
  std::mt19937_64 rng(7);
  for (int rep = 0; rep < 20; ++rep) {
    const int n = 50 + rep * 7;
    std::vector<double> s(n);
    std::vector<int> y(n);
    std::uniform_int_distribution<int> level(0, 9);  // few levels -> many ties
    std::bernoulli_distribution coin(0.3 + 0.02 * rep);
    for (int i = 0; i < n; ++i) {
      y[i] = coin(rng) ? 1 : 0;
      s[i] = level(rng) + (y[i] ? 1.5 * (rep % 3) : 0.0);
    }
    y[0] = 1;
    y[1] = 0;
    EXPECT_NEAR(roc_auc(s, y), auc_pairwise(s, y), 1e-12) << "rep " << rep;
  }
}

TEST(RocAuc, BadInputThrows) {
  EXPECT_THROW(roc_auc({0.1, 0.2}, {1, 1}), std::invalid_argument);
  EXPECT_THROW(roc_auc({0.1, 0.2}, {1}), std::invalid_argument);
  EXPECT_THROW(roc_auc({0.1, NAN}, {1, 0}), std::invalid_argument);
  EXPECT_THROW(roc_auc({0.1, 0.2}, {1, 2}), std::invalid_argument);
}

TEST(DetectionMetrics, BalancedAccuracyAndDetectionTime) {
  // 4 failures: 3 alarmed at d = 0.2, 0.5, 0.3; 1 missed (d = 1). 5 successes: 1 false alarm.
  auto alarm_at = [](double d) {
    AlarmResult r;
    r.alarm = true;
    r.detection_time = d;
    return r;
  };
  std::vector<AlarmResult> a = {alarm_at(0.2), alarm_at(0.5), AlarmResult{}, alarm_at(0.3),
                                AlarmResult{},  alarm_at(0.9), AlarmResult{}, AlarmResult{}, AlarmResult{}};
  std::vector<int> y = {1, 1, 1, 1, 0, 0, 0, 0, 0};
  const auto m = detection_metrics(a, y);
  EXPECT_EQ(m.n_pos, 4u);
  EXPECT_EQ(m.n_neg, 5u);
  EXPECT_DOUBLE_EQ(m.tpr, 0.75);
  EXPECT_DOUBLE_EQ(m.tnr, 0.8);
  EXPECT_DOUBLE_EQ(m.balanced_accuracy, 0.775);
  EXPECT_DOUBLE_EQ(m.mean_detection_time, (0.2 + 0.5 + 1.0 + 0.3) / 4.0);
  // no failures: TPR undefined (NaN), TNR still defined
  const auto m2 = detection_metrics({AlarmResult{}, alarm_at(0.1)}, {0, 0});
  EXPECT_TRUE(std::isnan(m2.tpr));
  EXPECT_DOUBLE_EQ(m2.tnr, 0.5);
  EXPECT_THROW(detection_metrics({}, {}), std::invalid_argument);
}

// A constant band at 0.5: mu = 0.5, sigma = 0, scores {0, 0} -> lambda = 0.
FunctionalConformalBand flat_band() {
  ConformalConfig c;
  c.grid_points = 2;
  return FunctionalConformalBand::from_parts(c, {0.5, 0.5}, {0.0, 0.0}, {0.0, 0.0});
}

TEST(AlarmRule, FirstCrossingAfterCalibrationAndDetectionTime) {
  const auto band = flat_band();
  ScoreCurve c;
  c.q = {0.9, 0.9, 0.1, 0.2, 0.6, 0.7, 0.1, 0.1, 0.1, 0.1};  // T = 10
  c.t0 = 2;  // steps 0, 1 are calibration: their 0.9 must not alarm
  const auto r = first_alarm(c, band, 0.1);
  ASSERT_TRUE(r.alarm);
  EXPECT_EQ(r.t_alarm, 4u);
  EXPECT_EQ(r.w_star, 5u);
  EXPECT_EQ(r.n_windows, 10u);
  EXPECT_DOUBLE_EQ(r.detection_time, 0.5);
  // strict inequality: equal to the band is no alarm
  c.q = {0.1, 0.5, 0.5, 0.5};
  c.t0 = 0;
  EXPECT_FALSE(first_alarm(c, band, 0.1).alarm);
  EXPECT_DOUBLE_EQ(first_alarm(c, band, 0.1).detection_time, 1.0);
  // calibration covering the whole rollout: never an alarm
  c.q = {0.9, 0.9};
  c.t0 = 2;
  EXPECT_FALSE(first_alarm(c, band, 0.1).alarm);
}

TEST(AlphaSweep, MoreAlarmsAsAlphaGrows) {
  // band from 20 calibration curves of iid noise; test curves mixing raised and plain
  std::mt19937_64 rng(3);
  std::normal_distribution<double> noise(0.0, 0.05);
  auto make = [&](double shift) {
    ScoreCurve c;
    for (int t = 0; t < 30; ++t) c.q.push_back(0.3 + noise(rng) + (t >= 15 ? shift : 0.0));
    return c;
  };
  std::vector<ScoreCurve> cal;
  for (int i = 0; i < 20; ++i) cal.push_back(make(0.0));
  const auto band = FunctionalConformalBand::fit(cal, {});
  std::vector<ScoreCurve> test;
  std::vector<int> y;
  for (int i = 0; i < 40; ++i) {
    test.push_back(make(i % 2 ? 0.08 : 0.0));
    y.push_back(i % 2);
  }
  const auto sweep = alpha_sweep(test, y, band, {0.02, 0.05, 0.1, 0.2, 0.4});
  ASSERT_EQ(sweep.size(), 5u);
  for (std::size_t k = 1; k < sweep.size(); ++k) {
    EXPECT_LE(sweep[k].lambda, sweep[k - 1].lambda);
    EXPECT_GE(sweep[k].metrics.tpr, sweep[k - 1].metrics.tpr);
    EXPECT_LE(sweep[k].metrics.tnr, sweep[k - 1].metrics.tnr);
  }
  EXPECT_GT(sweep.back().metrics.tpr, sweep.front().metrics.tpr);
}

}  // namespace
}  // namespace guard
