// Detector + online monitor: step-by-step scores equal the offline dense curve,
// online alarms equal the offline alarm rule, save/load reproduces scores exactly,
// bad input and non-finite features.
#include <gtest/gtest.h>
#include <torch/torch.h>

#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>
#include <numeric>
#include <thread>

#include "guard/detect/monitor.h"
#include "guard_test_config.h"
#include "synthetic.h"

namespace guard {
namespace {

std::vector<std::size_t> iota(std::size_t n, std::size_t from = 0) {
  std::vector<std::size_t> v(n);
  std::iota(v.begin(), v.end(), from);
  return v;
}

std::string tmp(const std::string& name) {
  const auto dir = std::filesystem::path(GUARD_BINARY_DIR) / "tests" / "detect_tmp";
  std::filesystem::create_directories(dir);
  return (dir / name).string();
}

ClassifierConfig model_cfg(ClassifierType type) {
  ClassifierConfig m;
  m.type = type;
  m.hidden = 16;
  m.layers = 2;
  m.dropout = 0.1;
  m.heads = 4;
  m.ff_dim = 32;
  m.max_len = 12;
  return m;
}

// A detector over an untrained (seeded) classifier with a band fitted on its own curves:
// the monitor/offline equivalence does not depend on training.
Detector untrained_detector(ClassifierType type, const RolloutSet& set, int window = 12) {
  Classifier c(model_cfg(type), 17);
  const auto norm = FeatureNormalizer::fit(set, iota(set.size()), testing::kStream);
  std::vector<ScoreCurve> curves;
  for (const auto& e : set.rollouts)
    if (!e.failed)
      curves.push_back({dense_scores(c, norm, window, e, testing::kStream).q, post_calibration_start(e.calib)});
  WindowConfig w;
  w.length = window;
  w.per_episode = 4;
  return Detector(c, norm, w, FeatureLayout{}, FunctionalConformalBand::fit(curves, {}), 0.2, 50);
}

TEST(Monitor, StepByStepEqualsOfflineDenseCurve) {
  const auto set = testing::synthetic_set(12, 21, 20, 40);
  for (auto type : {ClassifierType::kGRU, ClassifierType::kLSTM, ClassifierType::kTransformer}) {
    const auto det = untrained_detector(type, set);
    MonitorState mon(det);
    for (const auto& ep : set.rollouts) {
      const auto dense = det.dense_scores(ep, testing::kStream);
      const auto& x = testing::features(ep);
      mon.reset();
      double max_err = 0;
      for (std::size_t t = 0; t < x.length(); ++t) {
        const auto o = mon.step(x.step(t));
        EXPECT_EQ(o.t, t);
        max_err = std::max({max_err, std::abs(o.q - dense.q[t]), std::abs(o.p - dense.p_last[t])});
      }
      // batched padded evaluation vs one unpadded window: float32 reduction order only
      EXPECT_LT(max_err, 2e-6) << to_string(type) << " " << ep.id;
    }
  }
}

TEST(Monitor, OnlineAlarmsEqualOfflineRuleWithTheTrueHorizon) {
  // band from one set, alarms compared on another (an episode of the calibration set can sit
  // exactly on the band at its own maximum, where float32 rounding decides)
  const auto det = untrained_detector(ClassifierType::kGRU, testing::synthetic_set(30, 22, 20, 40));
  const auto set = testing::synthetic_set(30, 28, 20, 40);
  int alarms = 0;
  for (double alpha : {0.05, 0.2, 0.5}) {
    for (const auto& ep : set.rollouts) {
      const auto& x = testing::features(ep);
      MonitorOptions o;
      o.horizon = x.length();
      o.alpha = alpha;
      MonitorState mon(det, o);
      for (std::size_t t = 0; t < x.length(); ++t) {
        const auto out = mon.step(x.step(t));
        EXPECT_EQ(out.calibrating, ep.calib[t] == 1);
        if (out.calibrating) EXPECT_TRUE(std::isnan(out.threshold));
      }
      const auto off = det.alarm(ep, testing::kStream, alpha);
      EXPECT_EQ(mon.first_alarm_step() >= 0, off.alarm) << ep.id << " alpha " << alpha;
      if (off.alarm) EXPECT_EQ(mon.first_alarm_step(), static_cast<long>(off.t_alarm));
      alarms += off.alarm;
    }
  }
  EXPECT_GT(alarms, 5);  // the comparison covered alarming episodes
}

TEST(Monitor, NonFiniteFeaturesAreCountedNotFatal) {
  const auto set = testing::synthetic_set(6, 23, 20, 30);
  const auto det = untrained_detector(ClassifierType::kTransformer, set);
  MonitorState mon(det);
  const auto& x0 = testing::features(set.rollouts[0]);
  std::vector<float> x(x0.step(0), x0.step(0) + 7);
  mon.step(x);
  x[0] = NAN;
  x[2] = INFINITY;
  const auto o = mon.step(x);
  EXPECT_EQ(o.n_nonfinite, 2);
  EXPECT_EQ(mon.n_nonfinite(), 2u);
  EXPECT_TRUE(std::isfinite(o.q));
  EXPECT_THROW(mon.step(std::vector<float>(5, 0.f)), std::invalid_argument);
  mon.reset();
  EXPECT_EQ(mon.n_nonfinite(), 0u);
  EXPECT_EQ(mon.steps(), 0u);
}

TEST(Monitor, DetectorIsShareableAcrossThreads) {
  const auto set = testing::synthetic_set(8, 24, 20, 30);
  const auto det = untrained_detector(ClassifierType::kLSTM, set);
  std::vector<std::vector<double>> q(4);
  std::vector<std::thread> th;
  for (int k = 0; k < 4; ++k)
    th.emplace_back([&, k] {
      MonitorState mon(det);
      for (int rep = 0; rep < 3; ++rep) {
        mon.reset();
        const auto& x = testing::features(set.rollouts[k]);
        for (std::size_t t = 0; t < x.length(); ++t) q[k].push_back(mon.step(x.step(t)).q);
      }
    });
  for (auto& t : th) t.join();
  for (int k = 0; k < 4; ++k) {
    MonitorState mon(det);
    const auto& x = testing::features(set.rollouts[k]);
    for (std::size_t t = 0; t < x.length(); ++t) EXPECT_EQ(q[k][t], mon.step(x.step(t)).q);
  }
}

TEST(Detector, FitSaveLoadReproducesScoresExactly) {
  const auto set = testing::synthetic_set(50, 25);
  TrainConfig tc;
  tc.max_epochs = 8;
  tc.batch_size = 64;
  tc.lr = 3e-3;
  tc.window.length = 10;
  tc.window.per_episode = 6;
  DetectorFitReport rep;
  const auto det =
      fit_detector(set, iota(30), iota(20, 30), testing::kStream, model_cfg(ClassifierType::kTransformer), tc, {}, 0.1,
                   {}, &rep);
  EXPECT_EQ(rep.n_calibration_successes, 10u);
  EXPECT_EQ(rep.n_calibration_failures_ignored, 10u);
  const auto prefix = tmp("detector");
  det.save(prefix);
  const auto back = Detector::load(prefix);
  EXPECT_EQ(back.window().length, 10);
  EXPECT_EQ(back.alpha(), 0.1);
  EXPECT_EQ(back.horizon(), det.horizon());
  EXPECT_EQ(back.normalizer().mean, det.normalizer().mean);
  EXPECT_EQ(back.normalizer().scale, det.normalizer().scale);
  EXPECT_EQ(back.band().mu(), det.band().mu());
  EXPECT_EQ(back.band().sigma(), det.band().sigma());
  EXPECT_EQ(back.band().scores(), det.band().scores());
  for (std::size_t i = 30; i < 50; ++i) {
    const auto& ep = set.rollouts[i];
    const auto& s = testing::kStream;
    EXPECT_EQ(back.dense_scores(ep, s).q, det.dense_scores(ep, s).q) << ep.id;
    EXPECT_EQ(back.episode_score(ep, s), det.episode_score(ep, s));
    EXPECT_EQ(back.alarm(ep, s).t_alarm, det.alarm(ep, s).t_alarm);
  }
  // the weights file is readable by an independent safetensors parser (python json + struct)
  const auto script = tmp("st.py");
  std::ofstream(script) << "import json, struct, sys\n"
                           "b = open(sys.argv[1], 'rb').read()\n"
                           "n = struct.unpack('<Q', b[:8])[0]\n"
                           "h = json.loads(b[8:8+n])\n"
                           "t = h['head.weight']\n"
                           "assert t['dtype'] == 'F32' and t['shape'] == [1, 16], t\n"
                           "o = t['data_offsets']\n"
                           "v = struct.unpack('<16f', b[8+n+o[0]:8+n+o[1]])\n"
                           "print(' '.join('%.9g' % x for x in v))\n";
  const auto out = tmp("st.txt");
  ASSERT_EQ(std::system((std::string(GUARD_SYSTEM_PYTHON) + " " + script + " " + prefix + ".safetensors > " + out).c_str()), 0);
  std::ifstream in(out);
  at::Tensor w;
  for (const auto& [n, t] : det.classifier().named_tensors())
    if (n == "head.weight") w = t.flatten();
  ASSERT_TRUE(w.defined());
  for (int k = 0; k < 16; ++k) {
    float v;
    ASSERT_TRUE(in >> v);
    EXPECT_EQ(v, w[k].item<float>());
  }
}

TEST(Detector, LoadErrorsNameFileAndField) {
  const auto set = testing::synthetic_set(10, 26, 20, 30);
  const auto det = untrained_detector(ClassifierType::kGRU, set);
  const auto prefix = tmp("det_bad");
  det.save(prefix);
  auto expect_msg = [&](const std::vector<std::string>& parts) {
    try {
      Detector::load(prefix);
      FAIL() << "expected an error";
    } catch (const std::exception& e) {
      for (const auto& p : parts) EXPECT_NE(std::string(e.what()).find(p), std::string::npos) << e.what();
    }
  };
  // a missing field
  std::string text;
  {
    std::ifstream in(prefix + ".json");
    text.assign(std::istreambuf_iterator<char>(in), {});
  }
  auto j = nlohmann::json::parse(text);
  j["band"].erase("sigma");
  std::ofstream(prefix + ".json") << j.dump();
  expect_msg({"det_bad.json", "band.sigma", "missing"});
  // truncated weights
  det.save(prefix);
  std::filesystem::resize_file(prefix + ".safetensors", std::filesystem::file_size(prefix + ".safetensors") - 40);
  expect_msg({"det_bad.safetensors"});
  // a classifier config that does not match the weights
  det.save(prefix);
  j = nlohmann::json::parse(std::ifstream(prefix + ".json"));
  j["classifier"]["hidden"] = 8;
  std::ofstream(prefix + ".json") << j.dump();
  expect_msg({"det_bad.safetensors", "expected shape"});
}

TEST(Detector, FitRejectsTooFewCalibrationSuccesses) {
  const auto set = testing::synthetic_set(20, 27, 20, 30);
  TrainConfig tc;
  tc.max_epochs = 1;
  tc.window.length = 10;
  try {
    // calibration split {1, 3, 4}: only episode 4 is a success
    fit_detector(set, iota(10, 10), {1, 3, 4}, testing::kStream, model_cfg(ClassifierType::kGRU), tc, {}, 0.1);
    FAIL() << "expected an error";
  } catch (const std::invalid_argument& e) {
    EXPECT_NE(std::string(e.what()).find("at least 2 successful"), std::string::npos) << e.what();
  }
  EXPECT_THROW(fit_detector(set, iota(10), {}, testing::kStream, model_cfg(ClassifierType::kGRU), tc, {}, 0.1), std::invalid_argument);
  FeatureLayout bad;
  bad.lse_index = 9;
  EXPECT_THROW(fit_detector(set, iota(10), iota(10, 10), testing::kStream, model_cfg(ClassifierType::kGRU), tc, {}, 0.1, bad),
               std::invalid_argument);
}

}  // namespace
}  // namespace guard
