#include <gtest/gtest.h>

#include <cmath>
#include <limits>
#include <random>

#include "guard/probe/calibration.h"

namespace {

guard::ProbeConfig window(int start, int end) {
  guard::ProbeConfig c;
  c.calib_start = start;
  c.calib_end = end;
  return c;
}

}  // namespace

TEST(Calibration, ConstantThresholdAndEventByHand) {
  auto cfg = window(1, 2);
  cfg.gamma = 2;
  cfg.mu = 0.8;
  const double eps = cfg.eps;
  guard::OnlineCalibration cal(cfg);
  // t = 0: warm-up
  auto o0 = cal.update(0.5, 1.0, nullptr);
  EXPECT_EQ(o0.c, 1);
  EXPECT_EQ(o0.b, 0);
  EXPECT_EQ(o0.theta, 0.0);
  // t = 1, 2: the window; C = mean(S (E+eps)^2)
  auto o1 = cal.update(0.4, 2.0, nullptr);
  const double c1 = 0.4 * std::pow(2.0 + eps, 2);
  EXPECT_NEAR(o1.theta, 0.8 * c1 / std::pow(2.0 + eps, 2), 1e-12);
  EXPECT_EQ(o1.c, 1);
  auto o2 = cal.update(0.3, 1.0, nullptr);
  const double C = (c1 + 0.3 * std::pow(1.0 + eps, 2)) / 2;
  EXPECT_NEAR(cal.constant(), C, 1e-12);
  EXPECT_NEAR(o2.theta, 0.8 * C / std::pow(1.0 + eps, 2), 1e-12);
  EXPECT_EQ(o2.b, 0);  // no event while calibrating even though S < theta here
  EXPECT_TRUE(cal.calibrated());
  // t = 3: theta = mu C / (E+eps)^gamma, b = 1[S < theta]
  auto o3 = cal.update(0.5, 1.5, nullptr);
  const double th3 = 0.8 * C / std::pow(1.5 + eps, 2);
  EXPECT_NEAR(o3.theta, th3, 1e-12);
  EXPECT_EQ(o3.c, 0);
  EXPECT_EQ(o3.b, 0.5 < th3 ? 1 : 0);
  auto o4 = cal.update(0.01, 1.5, nullptr);
  EXPECT_EQ(o4.b, 1);
  EXPECT_EQ(cal.n_window_steps(), 2);
}

TEST(Calibration, EventEqualsNormalisedThresholdTest) {
  // Property 7: S < mu C / (E+eps)^g  <=>  S (E+eps)^g / C < mu.
  auto cfg = window(3, 9);
  cfg.gamma = 1.7;
  cfg.mu = 0.9;
  std::mt19937_64 rng(5);
  std::uniform_real_distribution<double> s(0.0, 1.0), e(0.0, 4.0);
  for (int ep = 0; ep < 20; ++ep) {
    guard::OnlineCalibration cal(cfg);
    int n_events = 0;
    for (int t = 0; t < 80; ++t) {
      const double S = s(rng), E = e(rng);
      auto o = cal.update(S, E, nullptr);
      if (t <= cfg.calib_end) {
        EXPECT_EQ(o.c, 1);
        EXPECT_EQ(o.b, 0);
        continue;
      }
      const bool normalised = S * std::pow(E + cfg.eps, cfg.gamma) / cal.constant() < cfg.mu;
      EXPECT_EQ(o.b == 1, normalised) << "episode " << ep << " t " << t;
      n_events += o.b;
    }
    EXPECT_GT(n_events, 0);
  }
}

TEST(Calibration, WindowEdgeCases) {
  // A one-step window at t = 0.
  guard::OnlineCalibration cal(window(0, 0));
  auto o0 = cal.update(0.2, 1.0, nullptr);
  EXPECT_EQ(o0.c, 1);
  EXPECT_NEAR(o0.theta, 0.8 * 0.2, 1e-6);
  EXPECT_NEAR(cal.constant(), 0.2 * std::pow(1.0 + 1e-8, 2), 1e-12);
  auto o1 = cal.update(0.1, 1.0, nullptr);
  EXPECT_EQ(o1.c, 0);
  EXPECT_EQ(o1.b, 1);  // 0.1 < 0.16
  // reset starts over
  cal.reset();
  EXPECT_EQ(cal.step(), 0);
  EXPECT_TRUE(std::isnan(cal.constant()));
  // A window ending past the episode is reported by the config.
  auto cfg = window(25, 35);
  EXPECT_TRUE(cfg.problems_for_episode(36).empty());
  auto p = cfg.problems_for_episode(30);
  ASSERT_EQ(p.size(), 1u);
  EXPECT_NE(p[0].find("ends past the episode of 30 chunk steps"), std::string::npos) << p[0];
  EXPECT_THROW(guard::OnlineCalibration(window(5, 4)), std::invalid_argument);
}

TEST(Calibration, NonFiniteWindowStepsAreSkippedAndCounted) {
  guard::ProbeWarnings w;
  guard::OnlineCalibration cal(window(0, 2));
  const double nan = std::numeric_limits<double>::quiet_NaN();
  cal.update(0.4, 1.0, &w);
  cal.update(nan, 1.0, &w);
  cal.update(0.2, 1.0, &w);
  EXPECT_EQ(w.calibration_skipped, 1);
  EXPECT_EQ(cal.n_window_steps(), 2);
  EXPECT_NEAR(cal.constant(), 0.3 * std::pow(1.0 + 1e-8, 2), 1e-12);
  // An all-NaN window leaves theta NaN and never raises an event.
  guard::OnlineCalibration bad(window(0, 1));
  bad.update(nan, nan, &w);
  bad.update(nan, 1.0, &w);
  auto o = bad.update(0.0, 1.0, &w);
  EXPECT_TRUE(std::isnan(o.theta));
  EXPECT_EQ(o.b, 0);
}

TEST(ProbeConfig, ValidationListsEveryProblem) {
  guard::ProbeConfig c;
  EXPECT_TRUE(c.problems().empty());
  c.rho_vis = 0.0;
  c.rho_lang = 1.5;
  c.lambda_p = 0.0;
  c.saliency_steps = 11;
  auto p = c.problems();
  ASSERT_EQ(p.size(), 4u);
  EXPECT_NE(p[0].find("rho_vis = 0, expected a fraction in (0, 1]"), std::string::npos) << p[0];
  EXPECT_NE(p[1].find("rho_lang = 1.5"), std::string::npos);
  EXPECT_NE(p[2].find("lambda_p"), std::string::npos);
  EXPECT_NE(p[3].find("saliency_steps = 11"), std::string::npos);
  try {
    c.validate();
    FAIL();
  } catch (const std::invalid_argument& e) {
    EXPECT_NE(std::string(e.what()).find("rho_vis"), std::string::npos);
    EXPECT_NE(std::string(e.what()).find("saliency_steps"), std::string::npos);
  }
  guard::ProbeConfig d;
  d.rho_vis = 1.0;  // the upper end is allowed
  EXPECT_TRUE(d.problems().empty());
  EXPECT_EQ(guard::parse_selection_mode("least"), guard::SelectionMode::kLeast);
  EXPECT_THROW(guard::parse_selection_mode("best"), std::invalid_argument);
}
