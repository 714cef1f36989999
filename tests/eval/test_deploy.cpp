// guard fit-detector's library half: the protocol's GUARD search and fit on a
// rollout file, saved as a detector folder; the loaded folder gives the same
// scores bit for bit, the online Monitor fed the recorded stream gives the
// offline dense scores and alarms, and damaged folders are one-line errors.
#include <gtest/gtest.h>
#include <torch/torch.h>

#include <cmath>
#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>

#include "guard/baselines/guard_scorer.h"
#include "guard/eval/deploy.h"
#include "scratch_dir.h"
#include "guard/eval/rollout_dataset.h"
#include "guard/testing/synthetic_rollouts.h"
#include "guard/io/hdf5.h"
#include "guard/monitor.h"

namespace fs = std::filesystem;
using nlohmann::json;

namespace {

const std::filesystem::path& scratch_dir() { return guard::testing::scratch_dir("guard_deploy_test_"); }

std::string deploy_dir(const std::string& name) {
  const auto d = scratch_dir() / name;
  fs::create_directories(d.parent_path());
  return d.string();
}

const std::string& deploy_file() {
  static const std::string path = [] {
    const auto p = deploy_dir("rollouts.h5");
    guard::eval::SyntheticRolloutConfig c;
    c.seed = 7;
    c.n_tasks = 4;
    c.episodes_per_task = 16;
    guard::eval::write_synthetic_rollouts(p, c);
    return p;
  }();
  return path;
}

guard::eval::EvalConfig deploy_config() {
  at::set_num_threads(1);
  guard::eval::EvalConfig cfg;
  cfg.guard_budget = 2;
  cfg.use_quick_budget();
  cfg.splits.seed = 3;
  return cfg;
}

// Fitted once for the tests below.
const guard::eval::DeployResult& fitted() {
  static const guard::eval::DeployResult res = [] {
    guard::eval::DatasetOptions o;
    o.leave_one_out_streams = false;
    const auto data = guard::eval::read_rollout_dataset(deploy_file(), o);
    guard::eval::DeployOptions d;
    d.alpha = 0.2;
    d.source = deploy_file();
    return guard::eval::fit_deployable_detector(data, deploy_config(), d);
  }();
  return res;
}

template <class Fn>
std::string error_of(Fn fn) {
  try {
    fn();
  } catch (const std::exception& e) {
    return e.what();
  }
  return "(no error)";
}

}  // namespace

TEST(Deploy, FitRecordsTheRunAndTheSplit) {
  const auto& res = fitted();
  const auto& b = *res.bundle;
  // the probe settings of the file's default variant, from its fingerprint
  EXPECT_EQ(b.probe.calib_start, 2);
  EXPECT_EQ(b.probe.calib_end, 4);
  EXPECT_DOUBLE_EQ(b.probe.rho_vis, 0.1);
  EXPECT_EQ(b.probe.selection, guard::SelectionMode::kTop);
  EXPECT_EQ(b.policy_identity, "synthetic-7");
  EXPECT_EQ(b.n_action_steps, 2);
  EXPECT_EQ(b.gripper, "binary");  // the file's fingerprint says how its streams executed the grip
  EXPECT_DOUBLE_EQ(b.detector.alpha(), 0.2);
  const auto card = json::parse(res.card_json);
  const auto& sp = card["split"];
  EXPECT_EQ(sp["train"].get<int>() + sp["selection"].get<int>() + sp["held_out"].get<int>(), card["data"]["episodes"].get<int>());
  EXPECT_EQ(card["data"]["episodes"].get<int>(), 64);
  EXPECT_EQ(card["search"].size(), 2u);
  EXPECT_GT(card["scores"]["held_out"]["n"].get<int>(), 0);
  EXPECT_NE(res.model_card.find("| held_out |"), std::string::npos);
  EXPECT_EQ(card["data"]["gripper"], "binary");
  EXPECT_NE(res.model_card.find("2 actions per chunk, binary grip"), std::string::npos);
  // the synthetic failures carry GUARD's signal: the held-out part ranks them above chance
  EXPECT_GT(card["scores"]["held_out"]["within_task_auc"].get<double>(), 0.6);
}

TEST(Deploy, SavedFolderGivesTheSameScoresAndTheMonitorEqualsOffline) {
  const auto& res = fitted();
  const auto dir = deploy_dir("detector");
  guard::save_detector_bundle(*res.bundle, dir, res.model_card);
  for (const char* f : {"guard.json", "detector.json", "detector.safetensors", "model_card.md"})
    EXPECT_TRUE(fs::is_regular_file(fs::path(dir) / f)) << f;
  const guard::DetectorBundle back = guard::load_detector_bundle(dir);
  EXPECT_TRUE(back.probe_differences(res.bundle->probe).empty());
  EXPECT_EQ(back.policy_identity, res.bundle->policy_identity);
  EXPECT_EQ(back.gripper, "binary");
  EXPECT_EQ(back.n_action_steps, 2);
  EXPECT_EQ(json::parse(back.info_json), json::parse(res.bundle->info_json));

  guard::eval::DatasetOptions o;
  o.leave_one_out_streams = false;
  const auto data = guard::eval::read_rollout_dataset(deploy_file(), o);
  const std::string stream = guard::streams::kGuard;
  int alarms = 0;
  for (const auto& r : data.set.rollouts) {
    const guard::FeatureStream& x = guard::feature_matrix(r, stream);  // (T, 7)
    const std::vector<std::uint8_t> calib = guard::calibration_flags(r, stream, back.detector.layout());
    EXPECT_EQ(back.detector.episode_score(r, stream), res.bundle->detector.episode_score(r, stream)) << r.id;
    const auto offline = back.detector.dense_scores(r, stream).q;
    const auto off_alarm = back.detector.alarm(r, stream);
    // the online monitor fed the recorded probe steps, with the episode's true length
    guard::MonitorOptions mo;
    mo.horizon = x.length();
    guard::Monitor monitor(back, mo);
    monitor.reset(0);
    long first = -1;
    for (std::size_t t = 0; t < x.length(); ++t) {
      const float* f = x.step(t);
      guard::ProbeStep ps;
      ps.S = f[0];
      ps.B = f[1];
      ps.E = f[2];
      ps.G = f[3];
      ps.theta = f[4];
      ps.c = static_cast<int>(f[5]);
      ps.b = static_cast<int>(f[6]);
      const guard::MonitorStep s = monitor.observe(ps);
      EXPECT_EQ(s.t, t);
      EXPECT_NEAR(s.q, offline[t], 1e-6) << r.id << " t " << t;
      EXPECT_EQ(s.calibrating, calib[t] == 1);
      if (s.alarm && first < 0) first = static_cast<long>(t);
    }
    EXPECT_EQ(first >= 0, off_alarm.alarm) << r.id;
    if (off_alarm.alarm) EXPECT_EQ(first, static_cast<long>(off_alarm.t_alarm)) << r.id;
    alarms += off_alarm.alarm;
  }
  EXPECT_GT(alarms, 3);  // the comparison covered alarming episodes
}

TEST(Deploy, DamagedFoldersAreOneLineErrors) {
  const auto& res = fitted();
  const auto good = deploy_dir("good");
  guard::save_detector_bundle(*res.bundle, good, res.model_card);
  struct Case {
    std::string expect;
    std::function<void(const fs::path&)> damage;
  };
  auto edit_json = [](const fs::path& p, const std::function<void(json&)>& f) {
    json j = json::parse(std::ifstream(p));
    f(j);
    std::ofstream(p, std::ios::trunc) << j.dump(2);
  };
  const std::vector<Case> cases = {
      {"guard.json: missing", [](const fs::path& d) { fs::remove(d / "guard.json"); }},
      {"guard.json: field version: expected 1, found 99",
       [&](const fs::path& d) { edit_json(d / "guard.json", [](json& j) { j["version"] = 99; }); }},
      {"guard.json: field format: expected",
       [&](const fs::path& d) { edit_json(d / "guard.json", [](json& j) { j["format"] = "other"; }); }},
      {"guard.json: probe: field calib_start: expected an integer, found string",
       [&](const fs::path& d) { edit_json(d / "guard.json", [](json& j) { j["probe"]["calib_start"] = "x"; }); }},
      {"guard.json: probe: field rho: unknown probe setting",
       [&](const fs::path& d) { edit_json(d / "guard.json", [](json& j) { j["probe"]["rho"] = 0.1; }); }},
      {"guard.json: field detector: expected a file name",
       [&](const fs::path& d) { edit_json(d / "guard.json", [](json& j) { j["detector"] = "../x.json"; }); }},
      {"detector.json: missing", [](const fs::path& d) { fs::remove(d / "detector.json"); }},
      {"detector.safetensors", [](const fs::path& d) { fs::remove(d / "detector.safetensors"); }},
      {"guard.json: not valid JSON", [](const fs::path& d) { std::ofstream(d / "guard.json", std::ios::trunc) << "{\"format\":"; }},
      {"guard.json: field gripper: expected \"continuous\", \"binary\" or \"\" (unknown), found \"half\"",
       [&](const fs::path& d) { edit_json(d / "guard.json", [](json& j) { j["gripper"] = "half"; }); }},
  };
  for (const auto& c : cases) {
    const auto dir = deploy_dir("damaged");
    fs::remove_all(dir);
    fs::copy(good, dir, fs::copy_options::recursive);
    c.damage(dir);
    const std::string msg = error_of([&] { guard::load_detector_bundle(dir); });
    EXPECT_NE(msg.find(c.expect), std::string::npos) << "expected '" << c.expect << "' in: " << msg;
    EXPECT_EQ(msg.find('\n'), std::string::npos) << msg;
  }
  EXPECT_NE(error_of([&] { guard::load_detector_bundle(good + "/guard.json"); }).find("not a folder"), std::string::npos);
  // a folder written before the gripper field loads, its grip mode unknown ("")
  const auto older = deploy_dir("older");
  fs::remove_all(older);
  fs::copy(good, older, fs::copy_options::recursive);
  edit_json(fs::path(older) / "guard.json", [](json& j) { j.erase("gripper"); });
  const guard::DetectorBundle ob = guard::load_detector_bundle(older);
  EXPECT_EQ(ob.gripper, "");
  EXPECT_EQ(ob.policy_identity, res.bundle->policy_identity);
}

TEST(Deploy, RefusesAFileWithoutFingerprintAndUnknownTasks) {
  guard::eval::DatasetOptions o;
  o.leave_one_out_streams = false;
  auto data = guard::eval::read_rollout_dataset(deploy_file(), o);
  guard::eval::DeployOptions d;
  d.source = "x.h5";
  d.tasks = {"task_0", "no_such_task"};
  const std::string unknown = error_of([&] { guard::eval::fit_deployable_detector(data, deploy_config(), d); });
  EXPECT_NE(unknown.find("task 'no_such_task' is not in x.h5 (it has task_0, task_1, task_2, task_3)"), std::string::npos) << unknown;
  data.fingerprint.clear();
  d.tasks.clear();
  const std::string old = error_of([&] { guard::eval::fit_deployable_detector(data, deploy_config(), d); });
  EXPECT_NE(old.find("x.h5: /fingerprint: missing"), std::string::npos) << old;
}
