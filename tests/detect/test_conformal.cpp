// Functional conformal band: closed-form moments and scores, resampling, the
// conformal false-alarm property on exchangeable successful curves, tracking of a
// time-varying mean, and bad input.
#include <gtest/gtest.h>

#include <cmath>
#include <cstdio>
#include <random>

#include "guard/detect/alarm.h"
#include "guard/detect/conformal.h"

namespace guard {
namespace {

TEST(Resample, LinearCurveIsReproducedAndEndpointsKept) {
  ScoreCurve c;
  for (int t = 0; t < 12; ++t) c.q.push_back(0.1 * t);
  c.t0 = 2;  // post-calibration part q(2..11), u = (t-2)/9
  const auto r = resample_post_calibration(c, 6);
  ASSERT_EQ(r.size(), 6u);
  for (int j = 0; j < 6; ++j) EXPECT_NEAR(r[j], 0.1 * (2.0 + 9.0 * j / 5.0), 1e-12);
  // a single post-calibration step gives a constant function
  c.t0 = 11;
  for (double v : resample_post_calibration(c, 4)) EXPECT_DOUBLE_EQ(v, 1.1);
  c.t0 = 12;
  EXPECT_THROW(resample_post_calibration(c, 4), std::invalid_argument);
}

TEST(Band, MomentsScoresAndQuantileMatchClosedForm) {
  // three curves on an aligned grid (T - t0 = J - 1): resampling is the identity
  ConformalConfig cfg;
  cfg.grid_points = 3;
  cfg.eps = 1e-3;
  std::vector<ScoreCurve> cs(3);
  cs[0].q = {0.9, 0.1, 0.2, 0.3};  // t0 = 1: the 0.9 in calibration is ignored
  cs[1].q = {0.9, 0.3, 0.2, 0.1};
  cs[2].q = {0.9, 0.2, 0.5, 0.2};
  for (auto& c : cs) c.t0 = 1;
  const auto b = FunctionalConformalBand::fit(cs, cfg);
  ASSERT_EQ(b.n(), 3u);
  const double mu[3] = {0.2, 0.3, 0.2};
  const double sd[3] = {0.1, std::sqrt((0.01 + 0.01 + 0.04) / 2.0), 0.1};
  for (int j = 0; j < 3; ++j) {
    EXPECT_NEAR(b.mu()[j], mu[j], 1e-12);
    EXPECT_NEAR(b.sigma()[j], sd[j], 1e-12);
  }
  // A_i = max_j (q_ij - mu_j)/(sd_j + eps)
  std::vector<double> A;
  for (const auto& c : cs) {
    double a = -1e9;
    for (int j = 0; j < 3; ++j) a = std::max(a, (c.q[1 + j] - mu[j]) / (sd[j] + cfg.eps));
    A.push_back(a);
  }
  std::sort(A.begin(), A.end());
  for (int i = 0; i < 3; ++i) EXPECT_NEAR(b.scores()[i], A[i], 1e-9);
  // n = 3: k = min(3, ceil(4 (1 - alpha)))
  EXPECT_EQ(b.k_alpha(0.5), 2u);   // ceil(2) = 2
  EXPECT_EQ(b.k_alpha(0.3), 3u);   // ceil(2.8) = 3
  EXPECT_EQ(b.k_alpha(0.05), 3u);  // ceil(3.8) = 4 -> capped at n
  EXPECT_DOUBLE_EQ(b.lambda(0.5), A[1]);
  const auto band = b.band(0.5);
  for (int j = 0; j < 3; ++j) EXPECT_NEAR(band[j], mu[j] + A[1] * (sd[j] + cfg.eps), 1e-12);
  // interpolation between grid points
  EXPECT_NEAR(b.threshold(0.25, 0.5), 0.5 * (band[0] + band[1]), 1e-12);
  EXPECT_NEAR(b.threshold(-1.0, 0.5), band[0], 1e-12);
  EXPECT_NEAR(b.threshold(2.0, 0.5), band[2], 1e-12);
  // k_alpha with (n+1)(1-alpha) an exact integer in decimal: n = 19, alpha = 0.05 -> 19
  std::vector<ScoreCurve> many(19);
  for (int i = 0; i < 19; ++i) many[i].q = {0.01 * i, 0.02 * i};
  const auto b19 = FunctionalConformalBand::fit(many, {});
  EXPECT_EQ(b19.k_alpha(0.05), 19u);
  EXPECT_EQ(b19.k_alpha(0.1), 18u);
}

// Exchangeable successful curves: a time-varying mean m(u), a random level and slope
// per rollout, a smooth random wiggle (as a window-mean score is smooth) and small iid
// noise; lengths and calibration ends vary.
struct CurveGen {
  std::mt19937_64 rng;
  int T_min, T_max;
  explicit CurveGen(uint64_t seed, int tmin = 40, int tmax = 80) : rng(seed), T_min(tmin), T_max(tmax) {}
  static double mean(double u) { return 0.1 + 0.6 * u; }
  ScoreCurve next() {
    std::uniform_int_distribution<int> len(T_min, T_max), cal(3, 8);
    std::normal_distribution<double> level(0.0, 0.05), slope(0.0, 0.05), amp(0.0, 0.03), noise(0.0, 0.002);
    std::uniform_real_distribution<double> phase(0.0, 6.283185307179586);
    ScoreCurve c;
    const int T = len(rng);
    c.t0 = static_cast<std::size_t>(cal(rng));
    const double a = level(rng), b = slope(rng), w1 = amp(rng), w2 = amp(rng), p1 = phase(rng), p2 = phase(rng);
    for (int t = 0; t < T; ++t) {
      const double u = normalized_time(static_cast<std::size_t>(std::max<int>(t, static_cast<int>(c.t0))), c.t0, T - 1);
      c.q.push_back(mean(u) + a + b * u + w1 * std::sin(6.0 * u + p1) + w2 * std::sin(11.0 * u + p2) + noise(rng));
    }
    return c;
  }
};

TEST(Band, FalseAlarmRateOnExchangeableSuccessesIsAtMostAlpha) {
  // R repetitions: fit on n successes, count alarms on m fresh successes. For exchangeable
  // scores the bound for one new curve is P(A > A_(k)) = 1 - k/(n+1) (0.099 here). As in
  // the paper, mu and sigma are estimated on the same n curves whose A_i are ranked, which
  // makes the calibration scores slightly optimistic (an excess that shrinks with n: about
  // +0.02 at n = 40, +0.01 at n = 100 with these curves); the dense rule also compares at the
  // rollout's own steps against the interpolated band (grid effect). Stated tolerance: 0.02.
  const int R = 60, n = 100, m = 50;
  const double alpha = 0.1;
  CurveGen gen(11);
  double alarms = 0, total = 0, exact_alarms = 0;
  for (int r = 0; r < R; ++r) {
    std::vector<ScoreCurve> cal;
    for (int i = 0; i < n; ++i) cal.push_back(gen.next());
    const auto band = FunctionalConformalBand::fit(cal, {});
    const double lam = band.lambda(alpha);
    for (int i = 0; i < m; ++i) {
      const auto c = gen.next();
      alarms += first_alarm(c, band, alpha).alarm ? 1 : 0;
      exact_alarms += band.nonconformity(c) > lam ? 1 : 0;
      total += 1;
    }
  }
  const double far = alarms / total, far_grid = exact_alarms / total;
  const double target = 1.0 - std::ceil((n + 1) * (1 - alpha)) / (n + 1);
  // std of the mean over R bands ~ sqrt(alpha (1-alpha) / n / R) ~ 0.004; tolerance 0.02
  std::printf("false-alarm rate: dense rule %.4f, grid %.4f, target %.4f\n", far, far_grid, target);
  EXPECT_LE(far, alpha + 0.02) << "dense-rule false-alarm rate";
  EXPECT_LE(far_grid, alpha + 0.02) << "grid nonconformity rate";
  EXPECT_NEAR(far_grid, target, 0.02) << "the band is not needlessly conservative either";
  EXPECT_NEAR(far, far_grid, 0.03) << "grid effects stay small";
}

TEST(Band, AlignedGridAlarmEqualsNonconformityExceedance) {
  // T - t0 = J - 1: every post-calibration step is a grid point, so the dense alarm rule
  // and A > lambda are the same event.
  ConformalConfig cfg;
  cfg.grid_points = 31;
  CurveGen gen(5, 36, 36);
  std::vector<ScoreCurve> cal;
  auto aligned = [&] {
    auto c = gen.next();
    c.t0 = 5;
    return c;
  };
  for (int i = 0; i < 30; ++i) cal.push_back(aligned());
  const auto band = FunctionalConformalBand::fit(cal, cfg);
  int agree = 0, alarms = 0;
  for (int i = 0; i < 300; ++i) {
    auto c = aligned();
    if (i % 3 == 0) c.q[20] += 0.1;  // some curves with a bump
    const bool a = first_alarm(c, band, 0.2).alarm;
    alarms += a;
    agree += a == (band.nonconformity(c) > band.lambda(0.2));
  }
  EXPECT_EQ(agree, 300);
  EXPECT_GT(alarms, 60);
}

TEST(Band, FollowsTimeVaryingMean) {
  CurveGen gen(21);
  std::vector<ScoreCurve> cal;
  for (int i = 0; i < 200; ++i) cal.push_back(gen.next());
  const auto b = FunctionalConformalBand::fit(cal, {});
  const int J = b.config().grid_points;
  for (int j = 0; j < J; ++j) {
    const double u = static_cast<double>(j) / (J - 1);
    EXPECT_NEAR(b.mu()[j], CurveGen::mean(u), 0.02) << "u=" << u;
  }
  const auto band = b.band(0.1);
  // the band rises with the mean (0.6 over the rollout) and stays above it
  EXPECT_GT(band.back() - band.front(), 0.45);
  for (int j = 0; j < J; ++j) EXPECT_GT(band[j], b.mu()[j]);
  // a constant threshold at the band's maximum would miss an early bump the band catches
  ScoreCurve c = gen.next();
  const std::size_t t_early = c.t0 + 3;
  c.q[t_early] = band.front() + 0.05;
  EXPECT_LT(c.q[t_early], *std::max_element(band.begin(), band.end()));
  const auto r = first_alarm(c, b, 0.1);
  EXPECT_TRUE(r.alarm);
}

TEST(Band, BadInput) {
  CurveGen gen(2);
  // fewer than 2 successful calibration curves
  try {
    FunctionalConformalBand::fit({gen.next()}, {});
    FAIL() << "expected an error";
  } catch (const std::invalid_argument& e) {
    EXPECT_NE(std::string(e.what()).find("at least 2"), std::string::npos) << e.what();
  }
  // curves without any post-calibration step do not count
  ScoreCurve cal_only;
  cal_only.q = {0.1, 0.2};
  cal_only.t0 = 2;
  EXPECT_THROW(FunctionalConformalBand::fit({gen.next(), cal_only}, {}), std::invalid_argument);
  const auto b = FunctionalConformalBand::fit({gen.next(), gen.next(), cal_only}, {});
  EXPECT_EQ(b.n(), 2u);
  EXPECT_EQ(b.n_skipped(), 1u);
  // NaN in a curve
  auto bad = gen.next();
  bad.q[4] = NAN;
  EXPECT_THROW(FunctionalConformalBand::fit({gen.next(), bad}, {}), std::invalid_argument);
  // eps must be > 0
  ConformalConfig c0;
  c0.eps = 0.0;
  EXPECT_FALSE(c0.problems().empty());
  EXPECT_THROW(FunctionalConformalBand::fit({gen.next(), gen.next()}, c0), std::invalid_argument);
  // alpha outside (0, 1)
  EXPECT_THROW(b.lambda(0.0), std::invalid_argument);
  EXPECT_THROW(b.lambda(1.0), std::invalid_argument);
}

TEST(Band, ZeroSigmaIsHandledByEps) {
  // identical (constant, exactly representable) calibration curves: sigma = 0 everywhere,
  // A_i = 0, band = mu + 0 * eps = mu
  ScoreCurve c;
  c.q = {0.25, 0.25, 0.25, 0.25};
  const auto b = FunctionalConformalBand::fit({c, c, c}, {});
  EXPECT_EQ(b.n_zero_sigma(), static_cast<std::size_t>(b.config().grid_points));
  for (double a : b.scores()) EXPECT_DOUBLE_EQ(a, 0.0);
  for (double v : b.band(0.1)) EXPECT_TRUE(std::isfinite(v));
  EXPECT_FALSE(first_alarm(c, b, 0.1).alarm);  // the same curve stays at the band
  ScoreCurve up = c;
  up.q[2] += 0.01;
  const auto r = first_alarm(up, b, 0.1);
  EXPECT_TRUE(r.alarm);
  EXPECT_EQ(r.t_alarm, 2u);
}

}  // namespace
}  // namespace guard
