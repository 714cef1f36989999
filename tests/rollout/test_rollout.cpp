// The monitored closed loop end to end on a tiny random policy: every field
// present with the right shapes, determinism, resume after a kill, shards.
#include <gtest/gtest.h>
#include <hdf5.h>
#include <torch/torch.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>
#include <functional>
#include <map>
#include <memory>
#include <numeric>
#include <set>
#include <sstream>
#include <thread>

#include "guard/core/flow_sampler.h"
#include "guard/detect/detector_bundle.h"
#include "guard/detect/scoring.h"
#include "guard/monitor.h"
#include "guard/rollout/loop_timing.h"
#include "guard/io/hdf5.h"
#include "guard/io/record_store.h"
#include "guard/probe/saliency.h"
#include "guard/rollout/embedding_target.h"
#include "guard/rollout/policy_eval.h"
#include "guard/rollout/runner.h"
#include "guard/rollout/takeover.h"
#include "guard/sim/demos.h"
#include "guard_test_config.h"
#include "h5py_holder.h"
#include "fault_injection.h"
#include "tiny_loop_policy.h"
#include "scratch_dir.h"

namespace fs = std::filesystem;
using guard::rollout::EpisodeRecord;

namespace {

guard::rollout::RolloutConfig tiny_config() {
  guard::rollout::RolloutConfig c;
  c.tasks = {"pick_place_bowl", "press_button"};
  c.episodes_per_task = 2;
  c.seed = 17;
  c.n_samples = 3;
  c.probe.calib_start = 2;
  c.probe.calib_end = 4;
  c.record_frames = true;
  return c;
}

std::string tmp_path(const std::string& name) {
  return (guard::testing::scratch_dir("guard_rollout_test_") / name).string();
}

std::vector<EpisodeRecord> read_all(const std::string& path) {
  auto f = guard::io::Hdf5File::open(path, guard::io::FileMode::kReadOnly);
  auto data = f.open_group("data");
  std::vector<EpisodeRecord> out;
  for (const auto& name : data.list_groups()) out.push_back(guard::rollout::read_episode(data.open_group(name)));
  return out;
}

// Field-wise equality of everything but the wall-clock timings.
void expect_same(const EpisodeRecord& a, const EpisodeRecord& b) {
  EXPECT_EQ(a.global_index, b.global_index);
  EXPECT_EQ(a.seed, b.seed);
  EXPECT_EQ(a.success, b.success);
  EXPECT_EQ(a.length, b.length);
  EXPECT_EQ(a.saliency, b.saliency);
  EXPECT_EQ(a.embedding_saliency, b.embedding_saliency);
  ASSERT_EQ(a.variants.size(), b.variants.size());
  for (std::size_t v = 0; v < a.variants.size(); ++v) {
    EXPECT_EQ(a.variants[v].features, b.variants[v].features) << a.variants[v].name;
    EXPECT_EQ(a.variants[v].selected_visual, b.variants[v].selected_visual);
  }
  EXPECT_EQ(a.prefix_embedding, b.prefix_embedding);
  EXPECT_EQ(a.pre_velocity, b.pre_velocity);
  EXPECT_EQ(a.sampled_chunks, b.sampled_chunks);
  EXPECT_EQ(a.executed_chunk, b.executed_chunk);
  EXPECT_EQ(a.agentview_rgb, b.agentview_rgb);
}

class RolloutTest : public ::testing::Test {
 protected:
  static void SetUpTestSuite() {
    at::set_num_threads(1);
    policy_ = new guard::testing::TinyLoopPolicy(3);
    full_ = tmp_path("full.h5");
    fs::remove(full_);
    guard::rollout::collect_rollouts(*policy_, tiny_config(), full_, false);
  }
  static void TearDownTestSuite() {
    delete policy_;
    fs::remove_all(fs::path(full_).parent_path());
  }
  static guard::testing::TinyLoopPolicy* policy_;
  static std::string full_;
};
guard::testing::TinyLoopPolicy* RolloutTest::policy_ = nullptr;
std::string RolloutTest::full_;

}  // namespace

TEST_F(RolloutTest, EveryFieldIsPresentWithTheRightShapes) {
  auto eps = read_all(full_);
  ASSERT_EQ(eps.size(), 4u);
  const auto cfg = tiny_config();
  for (const auto& r : eps) {
    EXPECT_TRUE(r.problems().empty());
    EXPECT_EQ(r.task_name, cfg.tasks[r.global_index / 2]);
    EXPECT_FALSE(r.instruction.empty());
    EXPECT_GT(r.n_chunks, cfg.probe.calib_end);
    EXPECT_EQ(r.n_chunks, (r.length + 9) / 10);  // 10 actions per chunk
    EXPECT_EQ(r.n_positions, 16 + 16 + 8 + 1);
    EXPECT_EQ(r.embed_dim, guard::testing::TinyLoopPolicy::kE);
    EXPECT_EQ(r.flow_steps, 4);
    EXPECT_EQ(r.expert_width, 32);
    EXPECT_EQ(r.n_samples, 3);
    EXPECT_EQ(r.horizon, 10);
    EXPECT_EQ(r.image_size, 64);
    EXPECT_EQ(r.embedding_saliency.size(), r.saliency.size());
    ASSERT_EQ(r.variants.size(), 6u);
    EXPECT_EQ(r.variants[0].name, "kv_top_10");
    EXPECT_EQ(r.variants[0].k_vis, 4);    // ceil(0.1 * 32)
    EXPECT_EQ(r.variants[2].k_vis, 16);   // 50 %
    for (const auto& v : r.variants) {
      for (int t = 0; t < r.n_chunks; ++t) {
        const double* x = &v.features[static_cast<std::size_t>(t) * 7];
        EXPECT_EQ(v.ok[t], 1);
        EXPECT_TRUE(std::isfinite(x[0]) && x[0] >= 0) << v.name << " S at " << t;
        EXPECT_GE(x[2], 0.0);                           // E
        EXPECT_LE(x[2], std::log(double(r.n_positions)));
        EXPECT_EQ(x[5], t <= 4 ? 1.0 : 0.0);              // c
        if (t <= 4) EXPECT_EQ(x[6], 0.0);                 // b
      }
    }
    // Saliency is zero at padding and positive somewhere in each modality.
    double vis = 0, pad = 0;
    for (int i = 0; i < r.n_positions; ++i) {
      const auto k = static_cast<guard::TokenKind>(r.kinds[i]);
      if (k == guard::TokenKind::kVisual) vis += r.saliency[i];
      if (k == guard::TokenKind::kPadding) pad += r.saliency[i];
    }
    EXPECT_GT(vis, 0.0);
    EXPECT_EQ(pad, 0.0);
    // Commanded end-effector positions start from the tcp and move <= 1.5 cm per step.
    for (int t = 0; t < r.n_chunks; ++t) {
      const float* ee = &r.sampled_ee[static_cast<std::size_t>(t) * 3 * 10 * 3];
      const float* tcp = &r.tcp[static_cast<std::size_t>(t) * 3];
      for (int d = 0; d < 3; ++d) EXPECT_LE(std::abs(ee[d] - tcp[d]), 0.015 + 1e-5);
    }
    for (auto v : r.executed_chunk) EXPECT_LE(std::abs(v), 1.0f);
  }
}

TEST_F(RolloutTest, SameSeedGivesTheSameEpisode) {
  auto again = guard::rollout::run_episode(*policy_, tiny_config(), 1);
  auto eps = read_all(full_);
  expect_same(eps[1], again);
}

// The unmonitored evaluation loop executes the very chunks the monitored one
// does (same resets, same noise; the probes never change the action).
TEST_F(RolloutTest, PlainEvaluationExecutesTheMonitoredChunks) {
  auto eps = read_all(full_);
  const auto cfg = tiny_config();
  int successes = 0;
  for (const auto& r : eps) {
    const auto e = guard::rollout::run_plain_episode(*policy_, cfg, r.global_index);
    EXPECT_EQ(e.length, r.length);
    EXPECT_EQ(e.n_chunks, r.n_chunks);
    EXPECT_EQ(e.success, r.success);
    ASSERT_EQ(e.executed_chunk.size(), r.executed_chunk.size());
    for (std::size_t i = 0; i < e.executed_chunk.size(); ++i)
      ASSERT_NEAR(e.executed_chunk[i], r.executed_chunk[i], 1e-5) << "episode " << r.global_index << " value " << i;
    successes += r.success;
  }
  const auto res = guard::rollout::evaluate_policy(*policy_, cfg);
  ASSERT_EQ(res.tasks.size(), 2u);
  EXPECT_EQ(res.episodes, 4);
  EXPECT_EQ(res.successes, successes);
  EXPECT_EQ(res.tasks[0].episodes, 2);
  EXPECT_NEAR(res.tasks[1].mean_length, 0.5 * (eps[2].length + eps[3].length), 1e-9);
  EXPECT_NE(res.to_markdown().find("| **all** | " + std::to_string(successes) + "/4 |"), std::string::npos);
  // Per-episode outcomes, by global index, and their final world: the same as a rerun's.
  ASSERT_EQ(res.outcomes.size(), 4u);
  std::istringstream lines(res.episodes_jsonl());
  std::string line;
  for (std::size_t i = 0; i < 4; ++i) {
    const auto& o = res.outcomes[i];
    EXPECT_EQ(o.episode.global_index, static_cast<int>(i));
    EXPECT_EQ(o.task, cfg.tasks[i / 2]);
    EXPECT_EQ(o.episode.success, eps[i].success);
    EXPECT_EQ(o.episode.length, eps[i].length);
    EXPECT_EQ(o.seed, guard::rollout::episode_seed(cfg.seed, static_cast<int>(i)));
    const auto rerun = guard::rollout::run_plain_episode(*policy_, cfg, static_cast<int>(i));
    for (int k = 0; k < 3; ++k) EXPECT_EQ(o.episode.end_state.tcp_pos[k], rerun.end_state.tcp_pos[k]);
    ASSERT_TRUE(std::getline(lines, line));
    const auto j = nlohmann::json::parse(line);
    EXPECT_EQ(j.at("task").get<std::string>(), o.task);
    EXPECT_EQ(j.at("success").get<bool>(), o.episode.success);
    EXPECT_EQ(j.at("length").get<int>(), o.episode.length);
    for (int k = 0; k < 3; ++k) EXPECT_NEAR(j.at("end").at("tcp").at(k).get<double>(), o.episode.end_state.tcp_pos[k], 5e-5);
    // only what is on the table: every listed object is active, and every active one is listed
    std::size_t active = 0;
    for (std::size_t k = 0; k < guard::sim::kNumObjects; ++k) {
      const auto name = guard::sim::object_name(static_cast<guard::sim::Object>(k));
      active += o.episode.end_state.objects[k].active;
      EXPECT_EQ(j.at("end").at("objects").contains(name), o.episode.end_state.objects[k].active) << name;
    }
    EXPECT_EQ(j.at("end").at("objects").size(), active);
    EXPECT_GT(active, 0u);
  }
  EXPECT_FALSE(std::getline(lines, line));
  // One sub-goal per task here: its end-of-episode count is the success count.
  for (std::size_t k = 0; k < res.tasks.size(); ++k) {
    ASSERT_EQ(res.tasks[k].subgoal_end.size(), 1u);
    EXPECT_EQ(res.tasks[k].subgoal_end[0], res.tasks[k].successes);
    EXPECT_GE(res.tasks[k].subgoal_ever[0], res.tasks[k].subgoal_end[0]);
  }
}

// Sub-goals of a two-step task are tracked per episode (success = both met at the end,
// "ever" never below "end"), and --horizon-scale sets each task's step limit to
// round(limit x scale): episodes that do not succeed last exactly that long.
TEST_F(RolloutTest, SubgoalsAndHorizonScale) {
  auto cfg = tiny_config();
  cfg.tasks = {"drawer_put_cube", "press_button"};
  cfg.horizon_scale = 0.1;
  const int limits[] = {static_cast<int>(std::lround(0.1 * guard::sim::find_task("drawer_put_cube").max_steps)),
                        static_cast<int>(std::lround(0.1 * guard::sim::find_task("press_button").max_steps))};
  EXPECT_EQ(limits[0], 30);
  EXPECT_EQ(limits[1], 10);
  for (int i = 0; i < cfg.total_episodes(); ++i) {
    const auto e = guard::rollout::run_plain_episode(*policy_, cfg, i);
    const int task = i / cfg.episodes_per_task;
    ASSERT_EQ(e.subgoals_end.size(), task == 0 ? 2u : 1u);
    ASSERT_EQ(e.subgoals_ever.size(), e.subgoals_end.size());
    bool all = true;
    for (std::size_t k = 0; k < e.subgoals_end.size(); ++k) {
      all = all && e.subgoals_end[k];
      if (e.subgoals_end[k]) EXPECT_TRUE(e.subgoals_ever[k]);
    }
    EXPECT_EQ(all, e.success);
    if (!e.success) EXPECT_EQ(e.length, limits[task]) << "episode " << i;
    else EXPECT_LE(e.length, limits[task]);
  }
  const auto res = guard::rollout::evaluate_policy(*policy_, cfg);
  EXPECT_EQ(res.tasks[0].subgoal_end.size(), 2u);
  EXPECT_NE(res.to_markdown().find("| 1: "), std::string::npos);  // the two-step task's sub-goal column
  EXPECT_NE(res.to_json().find("subgoals_ever"), std::string::npos);
  EXPECT_THROW(guard::rollout::collect_rollouts(*policy_, cfg, tmp_path("scaled.h5"), false), std::invalid_argument);
  EXPECT_FALSE(fs::exists(tmp_path("scaled.h5")));
  cfg.horizon_scale = 0;
  EXPECT_FALSE(cfg.problems().empty());
}

// Replaying the executed actions reproduces the recorded frames bit for bit.
TEST_F(RolloutTest, ReplayedFramesEqualTheRecordedOnes) {
  auto eps = read_all(full_);
  for (const auto& r : eps) {
    const auto fr = guard::rollout::replay_frames(r, tiny_config().variation);
    ASSERT_EQ(static_cast<int>(fr.agentview.size()), r.n_chunks);
    std::vector<std::uint8_t> a, w;
    for (int t = 0; t < r.n_chunks; ++t) {
      a.insert(a.end(), fr.agentview[t].begin(), fr.agentview[t].end());
      w.insert(w.end(), fr.eye_in_hand[t].begin(), fr.eye_in_hand[t].end());
    }
    EXPECT_EQ(a, r.agentview_rgb) << "episode " << r.global_index;
    EXPECT_EQ(w, r.eye_in_hand_rgb);
  }
  // A file without frames keeps the image size, which is all a replay needs.
  {
    auto cfg = tiny_config();
    cfg.record_frames = false;
    cfg.tasks = {"press_button"};
    cfg.episodes_per_task = 1;
    const auto path = tmp_path("noframes.h5");
    fs::remove(path);
    guard::rollout::collect_rollouts(*policy_, cfg, path, false);
    const auto r = read_all(path).at(0);
    EXPECT_TRUE(r.agentview_rgb.empty());
    EXPECT_EQ(r.image_size, 64);
    EXPECT_EQ(guard::rollout::replay_frames(r, cfg.variation).agentview.size(), static_cast<std::size_t>(r.n_chunks));
  }
  // Another variation (other item placements) is not the recorded episode.
  const auto other = guard::rollout::replay_frames(eps[0], guard::sim::VariationConfig::nominal());
  EXPECT_NE(other.agentview[0], std::vector<std::uint8_t>(eps[0].agentview_rgb.begin(),
                                                          eps[0].agentview_rgb.begin() + other.agentview[0].size()));
}

TEST_F(RolloutTest, ResumeAfterAKillGivesTheSameFile) {
  const auto path = tmp_path("resumed.h5");
  fs::copy_file(full_, path, fs::copy_options::overwrite_existing);
  {
    // A kill after episode 1: episodes 2 and 3 missing, and episode 2 half written.
    auto f = guard::io::Hdf5File::open(path, guard::io::FileMode::kReadWrite);
    auto data = f.open_group("data");
    data.remove("ep_00002");
    data.remove("ep_00003");
    auto partial = data.create_group("ep_00002");
    partial.set_attr("global_index", 2);
    std::vector<float> junk(10, 1.0f);
    partial.write("guard/saliency", junk);
  }
  EXPECT_THROW(guard::rollout::collect_rollouts(*policy_, tiny_config(), path, /*resume=*/false), std::invalid_argument);
  auto sum = guard::rollout::collect_rollouts(*policy_, tiny_config(), path, /*resume=*/true);
  EXPECT_EQ(sum.resumed, 2);
  EXPECT_EQ(sum.dropped_incomplete, 1);
  EXPECT_EQ(sum.episodes, 2);
  auto a = read_all(full_), b = read_all(path);
  ASSERT_EQ(a.size(), b.size());
  for (std::size_t i = 0; i < a.size(); ++i) expect_same(a[i], b[i]);
  // A file from another collection is refused.
  auto other = tiny_config();
  other.seed = 18;
  EXPECT_THROW(guard::rollout::collect_rollouts(*policy_, other, path, true), guard::io::Hdf5Error);
}

// The real episode writer killed at every pwrite of an append (fault injection below HDF5,
// tests/fault_injection.h; half the buffer written first on odd points): the file reads as
// it was before the append, with no journal left; resumed at the first, a middle and the
// last point, the collection gives the file of an uninterrupted run, no episode twice.
TEST_F(RolloutTest, KilledAtEveryWriteOfAnEpisodeResumesToTheSameFile) {
  const auto base = tmp_path("kill_base.h5");
  fs::copy_file(full_, base, fs::copy_options::overwrite_existing);
  {
    auto f = guard::io::Hdf5File::open(base, guard::io::FileMode::kReadWrite);
    f.open_group("data").remove("ep_00003");
  }
  EpisodeRecord last;
  {
    auto f = guard::io::Hdf5File::open(full_, guard::io::FileMode::kReadOnly);
    last = guard::rollout::read_episode(f.open_group("data/ep_00003"));
  }
  auto append = [&](const std::string& path) {
    auto f = guard::io::Hdf5File::open(path, guard::io::FileMode::kReadWrite);
    {
      auto data = f.open_group("data");
      guard::rollout::write_episode(data, last);
    }
    f.close();
  };
  long writes = 0;
  {
    const auto probe = tmp_path("kill_probe.h5");
    fs::copy_file(base, probe, fs::copy_options::overwrite_existing);
    const long before = guard::testing::pwrite_calls();
    append(probe);
    writes = guard::testing::pwrite_calls() - before;
  }
  ASSERT_GT(writes, 5);
  const auto full = read_all(full_);
  const auto path = tmp_path("killed.h5");
  for (long k = 0; k < writes; ++k) {
    const std::string ctx = "killed at pwrite " + std::to_string(k) + " of " + std::to_string(writes);
    fs::copy_file(base, path, fs::copy_options::overwrite_existing);
    ASSERT_EQ(guard::testing::run_killed_at_pwrite(k, k % 2 == 1, [&] { append(path); }), guard::testing::kKilledExit) << ctx;
    const auto b = read_all(path);  // plays the journal back
    EXPECT_FALSE(fs::exists(path + ".journal")) << ctx;
    ASSERT_EQ(b.size(), 3u) << ctx;
    for (std::size_t i = 0; i < b.size(); ++i) expect_same(full[i], b[i]);
    if (k == 0 || k == writes / 2 || k == writes - 1) {
      fs::copy_file(base, path, fs::copy_options::overwrite_existing);
      ASSERT_EQ(guard::testing::run_killed_at_pwrite(k, k % 2 == 1, [&] { append(path); }), guard::testing::kKilledExit);
      const auto sum = guard::rollout::collect_rollouts(*policy_, tiny_config(), path, /*resume=*/true);
      EXPECT_EQ(sum.resumed, 3) << ctx;
      EXPECT_EQ(sum.episodes, 1) << ctx;
      const auto c = read_all(path);
      ASSERT_EQ(c.size(), full.size()) << ctx;
      for (std::size_t i = 0; i < c.size(); ++i) expect_same(full[i], c[i]);
    }
    if (HasFatalFailure()) return;
  }
}

namespace {

// The recorded default-variant stream of a record as a rollout with the "guard" stream (T, 7).
guard::RolloutFeatures rollout_of(const EpisodeRecord& r) {
  guard::RolloutFeatures ro;
  ro.id = guard::rollout::episode_group_name(r.global_index);
  ro.task_id = r.task_id;
  ro.failed = !r.success;
  const auto& f = r.variants.front().features;
  guard::FeatureStream& x = ro.streams[guard::streams::kGuard];
  x.step_shape = {7};
  x.data.assign(f.begin(), f.end());
  for (int t = 0; t < r.n_chunks; ++t) ro.calib.push_back(f[static_cast<std::size_t>(t) * 7 + 5] > 0.5 ? 1 : 0);
  return ro;
}

// A detector over an untrained (seeded) classifier for the tiny policy's streams, with its
// band fitted on `curves` (the recorded episodes' own curves, or zeros: an alarm at once).
std::shared_ptr<guard::DetectorBundle> tiny_detector(const std::vector<EpisodeRecord>& recs, bool alarm_at_once) {
  guard::RolloutSet set;
  for (const auto& r : recs) set.rollouts.push_back(rollout_of(r));
  guard::ClassifierConfig mc;
  mc.type = guard::ClassifierType::kGRU;
  mc.n_features = 7;
  mc.hidden = 8;
  mc.layers = 1;
  guard::Classifier c(mc, 5);
  std::vector<std::size_t> all(set.size());
  std::iota(all.begin(), all.end(), 0);
  const auto norm = guard::FeatureNormalizer::fit(set, all, guard::streams::kGuard);
  guard::WindowConfig w;
  w.length = 4;
  w.per_episode = 2;
  std::vector<guard::ScoreCurve> curves;
  for (const auto& ro : set.rollouts) {
    auto q = guard::dense_scores(c, norm, w.length, ro, guard::streams::kGuard).q;
    if (alarm_at_once) std::fill(q.begin(), q.end(), 0.0);
    curves.push_back({q, guard::post_calibration_start(ro.calib)});
  }
  guard::Detector det(c, norm, w, guard::FeatureLayout{}, guard::FunctionalConformalBand::fit(curves, {}), 0.2, 30);
  guard::ProbeConfig pc = tiny_config().probe;  // the default variant's settings as run_episode gives them
  pc.n_flow_steps = 4;
  return std::make_shared<guard::DetectorBundle>(guard::DetectorBundle{det, pc, "tiny-loop-3", 10, "{}", "test", "continuous"});
}

}  // namespace

// guard rollout --detector: every chunk step records the monitor's q_t, tau_t and alarm from
// the default variant's probe step; q_t equals the offline dense score of the recorded
// stream, the alarm is q_t > tau_t after calibration, and the episodes are those of a run
// without a detector.
TEST_F(RolloutTest, OnlineAlarmsAreRecordedAndEqualTheOfflineScores) {
  const auto plain = read_all(full_);
  auto cfg = tiny_config();
  cfg.detector = tiny_detector(plain, false);
  const auto path = tmp_path("monitored.h5");
  fs::remove(path);
  guard::rollout::collect_rollouts(*policy_, cfg, path, false);
  const auto recs = read_all(path);
  ASSERT_EQ(recs.size(), plain.size());
  for (std::size_t i = 0; i < recs.size(); ++i) {
    const auto& r = recs[i];
    expect_same(plain[i], r);
    ASSERT_EQ(r.monitor_q.size(), static_cast<std::size_t>(r.n_chunks));
    const auto offline = cfg.detector->detector.dense_scores(rollout_of(r), guard::streams::kGuard).q;
    for (int t = 0; t < r.n_chunks; ++t) {
      const auto k = static_cast<std::size_t>(t);
      EXPECT_NEAR(r.monitor_q[k], offline[k], 1e-6) << r.global_index << " t " << t;
      const bool calibrating = r.variants.front().features[k * 7 + 5] > 0.5;
      EXPECT_EQ(std::isnan(r.monitor_tau[k]), calibrating || t < 2) << t;  // masked until the window has passed
      EXPECT_EQ(r.monitor_alarm[k] != 0, std::isfinite(r.monitor_tau[k]) && r.monitor_q[k] > r.monitor_tau[k]);
    }
    EXPECT_FALSE(r.stopped_on_alarm);
  }
  // the public loop (guard/monitor.h) on episode 1: Monitor::step samples the chunk and
  // scores it; its chunk, x_t and q_t are the runner's (which batches the variants' probes:
  // float rounding)
  {
    const auto& r = recs[1];
    guard::sim::Env env(guard::rollout::episode_env_config(cfg, r.global_index));
    auto obs = env.reset(r.seed);
    guard::Monitor monitor(*cfg.detector);
    monitor.reset(r.seed);
    const auto H = policy_->head().chunk_size(), A = policy_->head().action_dim();
    for (int t = 0; t < r.n_chunks; ++t) {
      const auto k = static_cast<std::size_t>(t);
      const auto enc = policy_->encode(obs);
      const guard::MonitorStep s = monitor.step(policy_->head(), enc.cache, guard::rollout::chunk_noise(r.seed, t, H, A));
      for (int f = 0; f < 7; ++f)
        EXPECT_NEAR(s.x[static_cast<std::size_t>(f)], r.variants.front().features[k * 7 + static_cast<std::size_t>(f)],
                    1e-4 * (1 + std::abs(s.x[static_cast<std::size_t>(f)])))
            << "t " << t << " feature " << f;
      EXPECT_NEAR(s.q, r.monitor_q[k], 1e-4) << "t " << t;
      EXPECT_EQ(s.alarm, r.monitor_alarm[k] != 0) << "t " << t;
      const auto acts = policy_->to_env_actions(s.actions, static_cast<int>(H));
      for (std::size_t h = 0; h < acts.size(); ++h)
        for (int d = 0; d < 4; ++d)
          EXPECT_EQ(acts[h][static_cast<std::size_t>(d)], r.executed_chunk[(k * static_cast<std::size_t>(H) + h) * 4 + static_cast<std::size_t>(d)]);
      for (int i = 0; i < policy_->n_action_steps() && !env.done(); ++i) obs = env.step(acts[static_cast<std::size_t>(i)]);
    }
    EXPECT_TRUE(env.done());
  }
  // a detector of other streams is refused before any episode, naming what differs
  auto other = std::make_shared<guard::DetectorBundle>(*cfg.detector);
  other->probe.calib_end = 5;
  cfg.detector = other;
  fs::remove(path);
  try {
    guard::rollout::collect_rollouts(*policy_, cfg, path, false);
    ADD_FAILURE() << "expected a refusal";
  } catch (const std::invalid_argument& e) {
    EXPECT_NE(std::string(e.what()).find("calib_end (detector 5, this run 4)"), std::string::npos) << e.what();
  }
  EXPECT_FALSE(fs::exists(path));
  other = std::make_shared<guard::DetectorBundle>(*tiny_detector(plain, false));
  other->policy_identity = "smolvla-0123";
  cfg.detector = other;
  try {
    guard::rollout::collect_rollouts(*policy_, cfg, path, false);
    ADD_FAILURE() << "expected a refusal";
  } catch (const std::invalid_argument& e) {
    EXPECT_NE(std::string(e.what()).find("policy smolvla-0123, this run's policy is tiny-loop-3"), std::string::npos) << e.what();
  }
  // a detector of binary-grip streams on a continuous-grip run: refused naming both modes
  // (the identity would differ too; the grip is the difference a user can mend with a flag)
  other = std::make_shared<guard::DetectorBundle>(*tiny_detector(plain, false));
  other->gripper = "binary";
  cfg.detector = other;
  try {
    guard::rollout::collect_rollouts(*policy_, cfg, path, false);
    ADD_FAILURE() << "expected a refusal";
  } catch (const std::invalid_argument& e) {
    EXPECT_NE(std::string(e.what()).find("with the binary grip, this run executes the continuous grip (--gripper binary)"),
              std::string::npos)
        << e.what();
  }
  EXPECT_FALSE(fs::exists(path));
}

// GUARD off the control path: AsyncMonitor's results equal Monitor::step's, step by step
// (the worker runs the same probe and detector on the same cache and noise), and the chunk
// the loop samples itself without autograd is the one the saliency pass samples; the timed
// loops execute the same episodes in every mode.
TEST_F(RolloutTest, AsyncMonitorGivesTheSynchronousResults) {
  const auto plain = read_all(full_);
  const auto bundle = tiny_detector(plain, false);
  const auto cfg = tiny_config();
  guard::sim::Env env(guard::rollout::episode_env_config(cfg, 2));
  const auto seed = guard::rollout::episode_seed(cfg.seed, 2);
  guard::Monitor sync(*bundle);
  guard::AsyncMonitor async(*bundle);
  sync.reset(seed);
  async.reset(seed);
  auto obs = env.reset(seed);
  const auto H = policy_->head().chunk_size(), A = policy_->head().action_dim();
  int t = 0;
  for (; !env.done(); ++t) {
    const auto enc = policy_->encode(obs);
    const auto noise = guard::rollout::chunk_noise(seed, t, H, A);
    at::Tensor chunk;
    {
      torch::NoGradGuard ng;
      chunk = guard::sample_flow(policy_->head(), enc.cache, noise, policy_->n_flow_steps(), 0);
    }
    async.submit(policy_->head(), enc.cache, noise);
    EXPECT_THROW(async.submit(policy_->head(), enc.cache, noise), std::logic_error);  // one step in flight
    const guard::MonitorStep a = async.result();
    const guard::MonitorStep s = sync.step(policy_->head(), enc.cache, noise);
    EXPECT_TRUE(torch::equal(a.actions, s.actions)) << "t " << t;
    EXPECT_TRUE(torch::allclose(chunk, s.actions, 1e-6, 1e-6)) << "t " << t;
    EXPECT_EQ(a.x, s.x) << "t " << t;
    EXPECT_EQ(a.q, s.q) << "t " << t;
    EXPECT_EQ(a.alarm, s.alarm) << "t " << t;
    const auto acts = policy_->to_env_actions(s.actions, static_cast<int>(H));
    for (int i = 0; i < policy_->n_action_steps() && !env.done(); ++i) obs = env.step(acts[static_cast<std::size_t>(i)]);
  }
  EXPECT_GT(t, 3);
  EXPECT_THROW(async.result(), std::logic_error);  // nothing in flight
  const auto none = guard::rollout::time_loop(*policy_, cfg, 2, nullptr, guard::rollout::LoopMonitor::kNone, 0);
  const auto on = guard::rollout::time_loop(*policy_, cfg, 2, bundle.get(), guard::rollout::LoopMonitor::kSync, 0);
  const auto off = guard::rollout::time_loop(*policy_, cfg, 2, bundle.get(), guard::rollout::LoopMonitor::kAsync, 0);
  EXPECT_EQ(none.lengths, on.lengths);
  EXPECT_EQ(on.lengths, off.lengths);
  EXPECT_EQ(on.alarms, off.alarms);
  EXPECT_EQ(none.lengths[0], plain[0].n_chunks);
}

// --stop-on-alarm ends each episode at its first alarm, before executing that chunk: with a
// band at zero the first step after calibration alarms.
TEST_F(RolloutTest, StopOnAlarmEndsTheEpisodeAtTheFirstAlarm) {
  const auto plain = read_all(full_);
  auto cfg = tiny_config();
  cfg.detector = tiny_detector(plain, true);
  cfg.stop_on_alarm = true;
  const auto path = tmp_path("stopped.h5");
  fs::remove(path);
  guard::rollout::collect_rollouts(*policy_, cfg, path, false);
  for (const auto& r : read_all(path)) {
    EXPECT_TRUE(r.stopped_on_alarm) << r.global_index;
    EXPECT_FALSE(r.success);
    ASSERT_FALSE(r.monitor_alarm.empty());
    EXPECT_EQ(r.monitor_alarm.back(), 1);
    EXPECT_EQ(std::count(r.monitor_alarm.begin(), r.monitor_alarm.end(), 1), 1);  // the first alarm is the last step
    EXPECT_EQ(r.n_chunks, 6) << "calibration window 2-4: chunk steps 0-5, the first monitored one (5) alarms";
    // the same steps as the unmonitored episode up to the stop
    const auto& p = plain[static_cast<std::size_t>(r.global_index)];
    for (std::size_t k = 0; k < r.variants.front().features.size(); ++k)
      EXPECT_EQ(r.variants.front().features[k], p.variants.front().features[k]);
  }
}

// --resume continues only the same run: each setting that changes an episode, changed
// alone, is refused with one line naming it (the old check compared only the seed and the
// counts, so another task list of the same length or another policy mixed two runs in one
// file); the file keeps its episodes.
TEST_F(RolloutTest, ResumeRefusesAnotherRunNamingTheSetting) {
  using guard::rollout::RolloutConfig;
  const auto path = tmp_path("refused.h5");
  struct Case {
    std::string key;
    std::function<void(RolloutConfig&)> change;
  };
  const std::vector<Case> cases = {
      {"tasks", [](RolloutConfig& c) { c.tasks = {"pick_place_bowl", "open_drawer"}; }},
      {"variation", [](RolloutConfig& c) { c.variation = guard::sim::VariationConfig::harder(); }},
      {"variants", [](RolloutConfig& c) { c.variants.pop_back(); }},
      {"n_samples", [](RolloutConfig& c) { c.n_samples = 4; }},
      {"probe", [](RolloutConfig& c) { c.probe.lambda_p = 0.1; }},
      {"record_frames", [](RolloutConfig& c) { c.record_frames = false; }},
      {"image_size", [](RolloutConfig& c) { c.image_size = 48; }},
      {"episodes_per_task", [](RolloutConfig& c) { c.episodes_per_task = 3; }},
      {"shard", [](RolloutConfig& c) { c.shard_index = 1; c.shard_count = 2; }},
  };
  auto expect_refused = [&](guard::rollout::LoopPolicy& policy, const RolloutConfig& cfg, const std::string& key) {
    fs::copy_file(full_, path, fs::copy_options::overwrite_existing);
    try {
      guard::rollout::collect_rollouts(policy, cfg, path, /*resume=*/true);
      ADD_FAILURE() << key << ": expected the resume to be refused";
    } catch (const guard::io::Hdf5Error& e) {
      const std::string msg = e.what();
      EXPECT_NE(msg.find("--resume refused"), std::string::npos) << msg;
      EXPECT_NE(msg.find(key), std::string::npos) << key << ": " << msg;
      EXPECT_EQ(msg.find('\n'), std::string::npos) << msg;
    }
    EXPECT_EQ(read_all(path).size(), 4u) << key;
  };
  for (const auto& c : cases) {
    auto cfg = tiny_config();
    c.change(cfg);
    expect_refused(*policy_, cfg, c.key);
  }
  guard::testing::TinyLoopPolicy other(4);  // other weights
  expect_refused(other, tiny_config(), "policy");
  at::set_num_threads(2);  // libtorch threads change the floating-point sums
  expect_refused(*policy_, tiny_config(), "threads");
  at::set_num_threads(1);
  // the same run resumes (nothing left to do)
  fs::copy_file(full_, path, fs::copy_options::overwrite_existing);
  const auto sum = guard::rollout::collect_rollouts(*policy_, tiny_config(), path, true);
  EXPECT_EQ(sum.resumed, 4);
  EXPECT_EQ(sum.episodes, 0);
  // a file written before fingerprints cannot be checked: refused, saying why
  {
    auto f = guard::io::Hdf5File::open(path, guard::io::FileMode::kReadWrite);
    f.remove_attr("fingerprint");
  }
  try {
    guard::rollout::collect_rollouts(*policy_, tiny_config(), path, true);
    ADD_FAILURE() << "expected the resume of a file without fingerprint to be refused";
  } catch (const guard::io::Hdf5Error& e) {
    EXPECT_NE(std::string(e.what()).find("/fingerprint: missing"), std::string::npos) << e.what();
  }
}

// The fingerprint lists every setting and compares key by key.
TEST(RolloutFingerprint, DifferencesNameTheKeyAndBothValues) {
  guard::testing::TinyLoopPolicy policy(3);
  auto a = tiny_config();
  auto b = a;
  b.seed = 99;
  const auto fa = guard::rollout::rollout_fingerprint(policy, a), fb = guard::rollout::rollout_fingerprint(policy, b);
  EXPECT_TRUE(guard::rollout::fingerprint_differences(fa, fa).empty());
  const auto d = guard::rollout::fingerprint_differences(fa, fb);
  ASSERT_EQ(d.size(), 1u);
  EXPECT_EQ(d[0], "seed (file 17, this run 99)");
  const auto j = nlohmann::json::parse(fa);
  for (const char* key : {"format_version", "suite", "tasks", "episodes_per_task", "seed", "variation", "image_size",
                          "record_frames", "n_samples", "variants", "probe", "policy", "n_action_steps", "n_flow_steps",
                          "threads", "gripper"})
    EXPECT_TRUE(j.contains(key)) << key;
  EXPECT_EQ(j["policy"], "tiny-loop-3");
  EXPECT_EQ(j["gripper"], "continuous");
  // a file written before the gripper field executed the continuous grip: no difference;
  // a binary-grip file differs in that key alone
  auto old = j;
  old.erase("gripper");
  EXPECT_TRUE(guard::rollout::fingerprint_differences(old.dump(), fa).empty());
  auto bin = j;
  bin["gripper"] = "binary";
  const auto db = guard::rollout::fingerprint_differences(bin.dump(), fa);
  ASSERT_EQ(db.size(), 1u);
  EXPECT_EQ(db[0], "gripper (file \"binary\", this run \"continuous\")");
  EXPECT_EQ(j["threads"], at::get_num_threads());
}

using guard::testing::H5pyHolder;
using guard::testing::have_h5py;

// A reader holding the file while the collection runs costs no episode: the finished ones
// wait (Progress::unwritten) and are written once it lets go; the file equals a run alone.
TEST_F(RolloutTest, AReaderHoldingTheFileCostsNoEpisode) {
  if (!have_h5py()) GTEST_SKIP() << "h5py is not installed for " GUARD_SYSTEM_PYTHON;
  const auto path = tmp_path("held.h5");
  fs::remove(path);
  std::unique_ptr<H5pyHolder> holder;
  std::vector<int> unwritten;
  auto sum = guard::rollout::collect_rollouts(*policy_, tiny_config(), path, false, [&](const guard::rollout::Progress& p) {
    unwritten.push_back(p.unwritten);
    if (p.done == 1) holder = std::make_unique<H5pyHolder>(path);  // held from episode 1 on
    if (p.done == 3) holder->release();
  });
  EXPECT_EQ(sum.episodes, 4);
  EXPECT_EQ(unwritten, (std::vector<int>{0, 1, 2, 0}));
  EXPECT_NE(guard::rollout::progress_line({2, 4, 1, 0, 1.0, 1, nullptr}).find("1 waiting"), std::string::npos);
  auto a = read_all(full_), b = read_all(path);
  ASSERT_EQ(a.size(), b.size());
  for (std::size_t i = 0; i < a.size(); ++i) expect_same(a[i], b[i]);
}

// Still held when the last episode is done (past busy_wait_s): the unwritten episodes go to a
// file of their own, the error names it, and merging it with the main file gives the whole run.
TEST_F(RolloutTest, StillHeldAtTheEndTheEpisodesGoToASideFile) {
  if (!have_h5py()) GTEST_SKIP() << "h5py is not installed for " GUARD_SYSTEM_PYTHON;
  const auto path = tmp_path("held_end.h5");
  fs::remove(path);
  auto cfg = tiny_config();
  cfg.busy_wait_s = 1;
  std::unique_ptr<H5pyHolder> holder;
  std::string spill;
  try {
    guard::rollout::collect_rollouts(*policy_, cfg, path, false, [&](const guard::rollout::Progress& p) {
      if (p.done == 2) holder = std::make_unique<H5pyHolder>(path);
    });
    ADD_FAILURE() << "expected an error naming the side file";
  } catch (const guard::io::Hdf5Error& e) {
    const std::string msg = e.what();
    EXPECT_NE(msg.find("2 unwritten episodes are in"), std::string::npos) << msg;
    spill = msg.substr(msg.find(" are in ") + 8);
    spill = spill.substr(0, spill.find(" (guard merge"));
  }
  holder.reset();
  ASSERT_TRUE(fs::exists(spill)) << spill;
  const auto merged = tmp_path("held_merged.h5");
  EXPECT_EQ(guard::rollout::merge_rollouts({path, spill}, merged), 4);
  auto a = read_all(full_), b = read_all(merged);
  ASSERT_EQ(a.size(), b.size());
  for (std::size_t i = 0; i < a.size(); ++i) expect_same(a[i], b[i]);
}

// The reader checks what it casts and what it allocates: an attribute outside int range
// (it wrapped: n_chunks = 2^32 read as 0) and a T-indexed dataset whose rows differ from
// n_chunks are one-line errors naming the attribute or dataset (found by fuzz_rollout_reader).
TEST_F(RolloutTest, ReaderRefusesOutOfRangeAttributesAndRows) {
  const auto path = tmp_path("bad_attrs.h5");
  auto expect_read_error = [&](const std::function<void(guard::io::Hdf5Group&)>& damage, const std::string& want) {
    fs::copy_file(full_, path, fs::copy_options::overwrite_existing);
    {
      auto f = guard::io::Hdf5File::open(path, guard::io::FileMode::kReadWrite);
      auto g = f.open_group("data/ep_00000");
      damage(g);
    }
    auto f = guard::io::Hdf5File::open(path, guard::io::FileMode::kReadOnly);
    try {
      guard::rollout::read_episode(f.open_group("data/ep_00000"));
      ADD_FAILURE() << "expected an error containing " << want;
    } catch (const guard::io::Hdf5Error& e) {
      EXPECT_NE(std::string(e.what()).find(want), std::string::npos) << e.what();
      EXPECT_EQ(std::string(e.what()).find('\n'), std::string::npos);
    }
  };
  expect_read_error([](auto& g) { g.set_attr("n_chunks", std::int64_t{1} << 32); },
                    "attribute n_chunks = 4294967296, expected 0..2147483647");
  expect_read_error([](auto& g) { g.set_attr("global_index", std::int64_t{-5}); }, "attribute global_index = -5");
  expect_read_error([](auto& g) { g.set_attr("n_chunks", g.attr_int64("n_chunks") + 1); }, "rows (n_chunks), found first extent");
}

// Two worker threads sharing the policy write the same episodes as one.
TEST_F(RolloutTest, TwoJobsGiveTheSameFile) {
  const auto path = tmp_path("jobs2.h5");
  fs::remove(path);
  int calls = 0;
  auto sum = guard::rollout::collect_rollouts(*policy_, tiny_config(), path, false,
                                              [&](const guard::rollout::Progress& p) { calls += p.last != nullptr; }, 2);
  EXPECT_EQ(sum.episodes, 4);
  EXPECT_EQ(calls, 4);
  auto a = read_all(full_), b = read_all(path);
  ASSERT_EQ(a.size(), b.size());
  for (std::size_t i = 0; i < a.size(); ++i) expect_same(a[i], b[i]);
  const auto plain1 = guard::rollout::evaluate_policy(*policy_, tiny_config(), {}, 1);
  const auto plain2 = guard::rollout::evaluate_policy(*policy_, tiny_config(), {}, 2);
  EXPECT_EQ(plain1.to_markdown(), plain2.to_markdown());
  EXPECT_EQ(plain1.episodes_jsonl(), plain2.episodes_jsonl());  // same episodes, same order
}

TEST_F(RolloutTest, MergedShardsEqualOneRun) {
  std::vector<std::string> shards;
  for (int i = 0; i < 2; ++i) {
    auto cfg = tiny_config();
    cfg.shard_index = i;
    cfg.shard_count = 2;
    shards.push_back(tmp_path("shard" + std::to_string(i) + ".h5"));
    fs::remove(shards.back());
    auto sum = guard::rollout::collect_rollouts(*policy_, cfg, shards.back(), false);
    EXPECT_EQ(sum.episodes, 2);
  }
  const auto merged = tmp_path("merged.h5");
  EXPECT_EQ(guard::rollout::merge_rollouts(shards, merged), 4);
  auto a = read_all(full_), b = read_all(merged);
  ASSERT_EQ(a.size(), b.size());
  for (std::size_t i = 0; i < a.size(); ++i) expect_same(a[i], b[i]);
  EXPECT_THROW(guard::rollout::merge_rollouts({shards[0], shards[0]}, tmp_path("dup.h5")), guard::io::Hdf5Error);

  // A merge names what is missing and leaves nothing at --out: a shard of the split, a shard
  // file, an episode of a shard cut short (a cancelled job).
  auto merge_error = [&](const std::vector<std::string>& in, const std::string& out) {
    fs::remove(out);
    try {
      guard::rollout::merge_rollouts(in, out);
    } catch (const std::exception& e) {
      EXPECT_FALSE(fs::exists(out)) << out;
      for (const auto& f : fs::directory_iterator(fs::path(out).parent_path()))
        EXPECT_EQ(f.path().string().find(out + ".merging-"), std::string::npos) << f.path();
      return std::string(e.what());
    }
    return std::string("(no error)");
  };
  const auto out = tmp_path("merged_bad.h5");
  EXPECT_NE(merge_error({shards[1]}, out).find("merge: shards 0 of 2 missing"), std::string::npos) << merge_error({shards[1]}, out);
  EXPECT_NE(merge_error({shards[0], tmp_path("no_such_shard.h5")}, out).find("1 of 2 shard files missing: " + tmp_path("no_such_shard.h5")),
            std::string::npos);
  {
    // shard 1 with one of its episodes lost: copy it without ep of global index 3
    const auto cut = tmp_path("shard1_cut.h5");
    fs::remove(cut);
    fs::copy_file(shards[1], cut);
    {
      auto f = guard::io::Hdf5File::open(cut, guard::io::FileMode::kReadWrite);
      auto data = f.open_group("data");
      for (const auto& name : guard::io::list_records(data, "ep_"))
        if (data.open_group(name).attr_int64("global_index") == 3) H5Ldelete(static_cast<hid_t>(data.id()), name.c_str(), H5P_DEFAULT);
    }
    const auto e = merge_error({shards[0], cut}, out);
    EXPECT_NE(e.find("merge: 1 of 4 episodes missing, global indices 3 (shard 1: " + cut + ")"), std::string::npos) << e;
  }
}

// Two expert demos each of close_drawer and press_button (short tasks), written afresh.
std::string two_task_demos(const std::string& name) {
  const auto path = tmp_path(name);
  fs::remove(path);
  guard::sim::DemoCollectConfig dc;
  dc.tasks = {"close_drawer", "press_button"};
  dc.episodes_per_task = 2;
  dc.out_path = path;
  guard::sim::collect_demos(dc);
  return path;
}

// The open-loop check against a policy whose every action is (0, 0, 0, +1): its move
// error is the expert's own mean squared move and its grip agreement the expert's
// share of closed-gripper (positive) steps, both computed here from the file.
TEST(OpenLoop, ConstantPolicyErrorsHaveTheirClosedForm) {
  struct Constant : guard::testing::TinyLoopPolicy {
    Constant() : TinyLoopPolicy(5) {}
    std::vector<guard::sim::Action> to_env_actions(const at::Tensor&, int n) override {
      return std::vector<guard::sim::Action>(static_cast<std::size_t>(n), guard::sim::Action{0, 0, 0, 1});
    }
    int n_action_steps() const override { return 3; }
  } policy;
  const auto path = two_task_demos("open_loop_demos.h5");
  const int stride = 4;
  const auto res = guard::rollout::open_loop_error(policy, path, stride, 1, 1);  // first demo of each task
  ASSERT_EQ(res.tasks.size(), 2u);
  double move = 0, first = 0, grip = 0;
  int steps = 0, frames = 0;
  for (const auto& task : {"close_drawer", "press_button"}) {
    for (const auto& name : guard::sim::list_demos(path)) {
      const auto d = guard::sim::read_demo(path, name);
      if (d.task_id != task) continue;
      for (int t = 0; t < d.steps; t += stride, ++frames)
        for (int i = 0; i < 3 && t + i < d.steps; ++i, ++steps) {
          const float* e = d.actions.data() + 4 * (t + i);
          const double m = (double(e[0]) * e[0] + double(e[1]) * e[1] + double(e[2]) * e[2]) / 3;
          move += m;
          if (i == 0) first += m;
          grip += e[3] > 0;
        }
      break;  // max_demos_per_task = 1
    }
  }
  EXPECT_EQ(res.all.frames, frames);
  EXPECT_NEAR(res.all.mse_move, move / steps, 1e-9);
  EXPECT_NEAR(res.all.expert_move_sq, move / steps, 1e-9);
  EXPECT_NEAR(res.all.mse_move_first, first / frames, 1e-9);
  EXPECT_NEAR(res.all.grip_agreement, grip / steps, 1e-12);
  EXPECT_GT(res.all.mse_move, 0.0);
  EXPECT_EQ(res.tasks[0].frames + res.tasks[1].frames, frames);
  EXPECT_NE(res.to_markdown().find("**all**"), std::string::npos);
  EXPECT_THROW(guard::rollout::open_loop_error(policy, path, 0, 1, 1), std::invalid_argument);
  EXPECT_THROW(guard::rollout::open_loop_error(policy, tmp_path("missing.h5"), 4, 1, 1), std::exception);
  EXPECT_TRUE(std::isnan(res.all.mse_move_other_images));  // one demo per task: no other demo's frames
  // A policy that ignores its images scores the same with another demo's frames.
  const auto both = guard::rollout::open_loop_error(policy, path, stride, 1, 2);
  EXPECT_DOUBLE_EQ(both.all.mse_move_other_images, both.all.mse_move);
}

// The frames-swapped column against a policy whose dx is the mean agentview
// brightness: its errors with its own and with the partner demo's frames (the
// next demo of the task, at the same progress) are recomputed here from the file.
TEST(OpenLoop, OtherDemosFramesReachAnImageDependentPolicy) {
  struct Brightness : guard::testing::TinyLoopPolicy {
    Brightness() : TinyLoopPolicy(5) {}
    double mean = 0;
    guard::rollout::EncodedObservation encode(const guard::sim::Observation& obs) override {
      double s = 0;
      for (auto v : obs.agentview_rgb) s += v;
      mean = s / (255.0 * static_cast<double>(obs.agentview_rgb.size()));
      return TinyLoopPolicy::encode(obs);
    }
    std::vector<guard::sim::Action> to_env_actions(const at::Tensor&, int n) override {
      return std::vector<guard::sim::Action>(static_cast<std::size_t>(n), guard::sim::Action{static_cast<float>(mean), 0, 0, 1});
    }
    int n_action_steps() const override { return 2; }
  } policy;
  const auto path = two_task_demos("open_loop_swap_demos.h5");
  const int stride = 5;
  const auto res = guard::rollout::open_loop_error(policy, path, stride, 1, 2);
  std::vector<guard::sim::DemoEpisode> demos;
  for (const auto& name : guard::sim::list_demos(path)) demos.push_back(guard::sim::read_demo(path, name));
  auto brightness = [](const guard::sim::DemoEpisode& d, int t) {
    const std::size_t frame = static_cast<std::size_t>(d.height) * d.width * 3;
    double s = 0;
    for (std::size_t i = 0; i < frame; ++i) s += d.agentview_rgb[t * frame + i];
    return s / (255.0 * static_cast<double>(frame));
  };
  double own = 0, swapped = 0;
  int steps = 0;
  for (std::size_t j = 0; j < demos.size(); ++j) {
    const auto& d = demos[j];
    std::size_t partner = j;  // the other demo of the same task (two per task)
    for (std::size_t k = 0; k < demos.size(); ++k)
      if (k != j && demos[k].task_id == d.task_id) partner = k;
    ASSERT_NE(partner, j);
    const auto& o = demos[partner];
    for (int t = 0; t < d.steps; t += stride) {
      const int tc = static_cast<int>(std::lround(static_cast<double>(t) * (o.steps - 1) / (d.steps - 1)));
      const double m_own = brightness(d, t), m_other = brightness(o, tc);
      for (int i = 0; i < 2 && t + i < d.steps; ++i, ++steps) {
        const float* e = d.actions.data() + 4 * (t + i);
        const double rest = (double(e[1]) * e[1] + double(e[2]) * e[2]);
        const double d_own = double(float(m_own)) - e[0], d_other = double(float(m_other)) - e[0];
        own += (d_own * d_own + rest) / 3;
        swapped += (d_other * d_other + rest) / 3;
      }
    }
  }
  EXPECT_NEAR(res.all.mse_move, own / steps, 1e-9);
  EXPECT_NEAR(res.all.mse_move_other_images, swapped / steps, 1e-9);
  EXPECT_NE(res.all.mse_move_other_images, res.all.mse_move);
  EXPECT_NE(res.to_json().find("mse_move_other_images"), std::string::npos);
}

TEST(RolloutProgress, LineCountsOnlyThisProcessForTheEta) {
  guard::rollout::Progress p;
  p.done = 5;
  p.total = 10;
  p.successes = 2;
  p.resumed = 1;
  p.elapsed_s = 8;
  const auto line = guard::rollout::progress_line(p);
  EXPECT_EQ(line, "[" + std::string(15, '#') + std::string(15, '.') + "] 5/10 episodes, success 40 %, 8 s, ~10 s left");
}

TEST(RolloutConfig, ProblemsAreListed) {
  guard::rollout::RolloutConfig c;
  EXPECT_FALSE(c.problems().empty());  // no tasks
  c.tasks = {"pick_place_bowl", "no_such_task"};
  c.shard_index = 2;
  c.shard_count = 2;
  c.variants.push_back(c.variants.front());
  auto p = c.problems();
  std::string all;
  for (auto& s : p) all += s + "\n";
  EXPECT_NE(all.find("no_such_task"), std::string::npos) << all;
  EXPECT_NE(all.find("shard 2/2"), std::string::npos) << all;
  EXPECT_NE(all.find("repeated"), std::string::npos) << all;
}

#include "guard/policies/smolvla/checkpoint.h"
#include "guard/rollout/smolvla_loop_policy.h"
#include "guard/sim/tasks.h"

TEST(SmolVlaLoop, TinyCheckpointRunsTheMonitoredLoop) {
  at::set_num_threads(1);
  // A tiny random SmolVLA written as a LeRobot folder with its tokenizer.
  auto [cfg, tok] = guard::rollout::tiny_tabletop_spec();
  const auto dir = tmp_path("tiny_smolvla");
  {
    guard::smolvla::SmolVLA model(cfg, 4);
    auto& norm = model.normalizer();
    norm.features["observation.state"] = {guard::smolvla::NormMode::kMeanStd,
                                          {{"mean", std::vector<float>(8, 0.1f)}, {"std", std::vector<float>(8, 0.2f)}}};
    norm.features["action"] = {guard::smolvla::NormMode::kMeanStd,
                               {{"mean", std::vector<float>(4, 0.0f)}, {"std", std::vector<float>(4, 0.5f)}}};
    guard::smolvla::save_smolvla(model, dir);
    std::ofstream(fs::path(dir) / "tokenizer.json") << tok.to_json();
  }
  auto policy = guard::rollout::SmolVlaLoopPolicy::load(dir);
  EXPECT_EQ(policy->n_action_steps(), 6);
  EXPECT_EQ(policy->n_flow_steps(), 10);
  auto rc = tiny_config();
  rc.tasks = {"press_button"};
  rc.episodes_per_task = 1;
  rc.record_frames = false;
  rc.variants = {guard::rollout::default_variants()[0], guard::rollout::default_variants()[5]};  // KV and embedding
  auto r = guard::rollout::run_episode(*policy, rc, 0);
  EXPECT_TRUE(r.problems().empty());
  EXPECT_EQ(r.n_chunks, (r.length + 5) / 6);
  EXPECT_EQ(r.n_positions, 2 * 4 + 16 + 1);  // 4 tokens per camera, 16 language slots, state
  EXPECT_EQ(r.expert_width, 48);
  EXPECT_EQ(r.embed_dim, 64);
  for (const auto& v : r.variants)
    for (int t = 0; t < r.n_chunks; ++t) EXPECT_EQ(v.ok[t], 1) << v.name;
  // The embedding saliency by the chain rule from the KV pass equals a fresh
  // back-propagation through the flow chain and the VLM.
  {
    torch::NoGradGuard ng;
    guard::sim::EnvConfig ec;
    ec.task_id = "press_button";
    guard::sim::Env env(ec);
    const auto enc = policy->encode(env.reset(3));
    const auto H = policy->head().chunk_size(), A = policy->head().action_dim();
    const auto noise = guard::gaussian_noise({1, H, A}, 5);
    auto pc = guard::rollout::variant_probe_config(rc, guard::rollout::default_variants()[5]);
    pc.n_flow_steps = 10;
    const auto pass = guard::saliency_pass(policy->head(), enc.cache, noise, 10, pc.grad_steps(), nullptr);
    const auto xi = guard::gaussian_noise({1, H, A}, 6);
    const auto fresh = guard::rollout::embedding_probe(*policy, enc, noise, pass.actions, xi, pc);
    const auto chained = guard::rollout::embedding_probe(*policy, enc, noise, pass.actions, xi, pc, &pass);
    ASSERT_GT(fresh.saliency.max().item<float>(), 0.0f);
    EXPECT_TRUE(torch::allclose(chained.saliency, fresh.saliency, 1e-4, 1e-6))
        << (chained.saliency - fresh.saliency).abs().max().item<float>();
    EXPECT_EQ(chained.selection.visual, fresh.selection.visual);
    EXPECT_EQ(chained.selection.language, fresh.selection.language);
    EXPECT_NEAR(chained.responses.diff_both, fresh.responses.diff_both, 1e-6 * (1 + fresh.responses.diff_both));
  }
  // The chunk executed is the policy's own: GUARD never changes it.
  auto again = guard::rollout::run_episode(*policy, rc, 0);
  EXPECT_EQ(again.executed_chunk, r.executed_chunk);
  EXPECT_EQ(again.variants[1].features, r.variants[1].features);
  // The binary gripper: the same chunk executes with the same moves and the grip made +-1 by
  // its sign; the first chunk of an episode (same reset, same noise) is the continuous one's
  // with every grip so replaced. The mode enters the identity; continuous keeps the old one.
  {
    auto binary = guard::rollout::SmolVlaLoopPolicy::load(dir, 0, guard::rollout::GripperMode::kBinary);
    EXPECT_EQ(binary->gripper_mode(), guard::rollout::GripperMode::kBinary);
    EXPECT_EQ(policy->gripper_mode(), guard::rollout::GripperMode::kContinuous);
    EXPECT_NE(binary->identity(), policy->identity());
    EXPECT_EQ(guard::rollout::SmolVlaLoopPolicy::load(dir, 0, guard::rollout::GripperMode::kContinuous)->identity(),
              policy->identity());
    const auto H = policy->head().chunk_size(), A = policy->head().action_dim();
    auto chunk = guard::gaussian_noise({1, H, A}, 21);
    for (std::int64_t h = 0; h < H; ++h) chunk[0][h][3] = h % 2 ? -0.3f * static_cast<float>(h) : 0.2f * static_cast<float>(h + 1);
    const auto c = policy->to_env_actions(chunk, static_cast<int>(H));
    const auto b = binary->to_env_actions(chunk, static_cast<int>(H));
    ASSERT_EQ(b.size(), c.size());
    int closed = 0;
    for (std::size_t h = 0; h < c.size(); ++h) {
      for (int d = 0; d < 3; ++d) EXPECT_EQ(b[h][static_cast<std::size_t>(d)], c[h][static_cast<std::size_t>(d)]);
      EXPECT_EQ(b[h][3], c[h][3] > 0 ? 1.0f : -1.0f) << h;
      closed += b[h][3] > 0;
    }
    EXPECT_GT(closed, 0);  // both commands met
    EXPECT_LT(closed, static_cast<int>(c.size()));
    const auto rb = guard::rollout::run_episode(*binary, rc, 0);
    for (int k = 0; k < 6 * 4; ++k) {
      const auto v = r.executed_chunk[static_cast<std::size_t>(k)];
      EXPECT_EQ(rb.executed_chunk[static_cast<std::size_t>(k)], k % 4 == 3 ? (v > 0 ? 1.0f : -1.0f) : v) << k;
    }
    for (std::size_t k = 3; k < rb.executed_chunk.size(); k += 4) EXPECT_EQ(std::abs(rb.executed_chunk[k]), 1.0f) << k;
    EXPECT_THROW(guard::rollout::parse_gripper_mode("half"), std::invalid_argument);
    EXPECT_EQ(guard::rollout::parse_gripper_mode("binary"), guard::rollout::GripperMode::kBinary);
    EXPECT_STREQ(guard::rollout::gripper_mode_name(guard::rollout::GripperMode::kContinuous), "continuous");
  }
  // A folder without tokenizer.json is refused with the file named.
  fs::remove(fs::path(dir) / "tokenizer.json");
  try {
    guard::rollout::SmolVlaLoopPolicy::load(dir);
    FAIL();
  } catch (const std::exception& e) {
    EXPECT_NE(std::string(e.what()).find("tokenizer.json"), std::string::npos);
  }
}

// Paired scenes: episode k of every task resets from episode k of the first task's seed.
// The grounding check on hand-set first grasps: per split the share of grasps that took the
// named cube; over same-scene pairs naming different cubes for the same place where the first
// followed its words, how often the second did (hand count in the comments: 6 pairs, 2 both).
TEST(PolicyEvalGrounding, PairedScenesFirstGraspsAndTheSwappedColourCheck) {
  guard::rollout::RolloutConfig cfg;
  cfg.tasks = {"goal_put_red_bowl", "goal_put_green_bowl", "goal_put_yellow_bowl", "goal_open_drawer"};
  cfg.episodes_per_task = 2;
  cfg.seed = 4;
  EXPECT_NE(guard::rollout::reset_seed(cfg, 2), guard::rollout::reset_seed(cfg, 0));
  cfg.paired_scenes = true;
  for (int gi = 0; gi < 8; ++gi)
    EXPECT_EQ(guard::rollout::reset_seed(cfg, gi), guard::rollout::episode_seed(cfg.seed, gi % 2)) << gi;
  guard::rollout::PolicyEvalResult res;
  const int grasped[8] = {0, 1, 1, 1, -1, 0, -1, -1};  // red: follows, wrong; green: follows twice; yellow: none, wrong
  for (int gi = 0; gi < 8; ++gi) {
    guard::rollout::EpisodeOutcome o;
    o.task = cfg.tasks[static_cast<std::size_t>(gi / 2)];
    o.episode.global_index = gi;
    o.episode.first_grasped = grasped[gi];
    res.outcomes.push_back(o);
  }
  const auto j = res.grounding_json(2);
  const auto& train = j.at("first_grasp_is_the_named_cube").at("train");
  EXPECT_EQ(train.at("episodes").get<int>(), 4);  // the drawer task names no cube
  EXPECT_EQ(train.at("grasped_any").get<int>(), 4);
  EXPECT_EQ(train.at("named").get<int>(), 3);
  EXPECT_DOUBLE_EQ(train.at("rate_of_grasps").get<double>(), 0.75);
  const auto& held = j.at("first_grasp_is_the_named_cube").at("held_out_composition");
  EXPECT_EQ(held.at("grasped_any").get<int>(), 1);
  EXPECT_EQ(held.at("named").get<int>(), 0);
  // k = 0: red and green followed (each sees the other follow, yellow not): 4 pairs, 2 both;
  // k = 1: only green followed, red and yellow did not: 2 pairs, 0 both
  EXPECT_EQ(j.at("swapped_colour").at("pairs_where_the_first_followed").get<int>(), 6);
  EXPECT_EQ(j.at("swapped_colour").at("second_followed_its_colour").get<int>(), 2);
  EXPECT_NEAR(j.at("swapped_colour").at("rate").get<double>(), 1.0 / 3, 1e-12);
  EXPECT_FALSE(res.grounding_json(0).contains("swapped_colour"));
  guard::rollout::PolicyEvalResult old;  // tabletop episodes only: no check
  guard::rollout::EpisodeOutcome o;
  o.task = "pick_place_bowl";
  old.outcomes.push_back(o);
  EXPECT_TRUE(old.grounding_json(2).is_null());
}

#include "guard/sim/expert.h"

namespace {

// A LoopPolicy that executes a scripted expert: it steps a shadow Env reset like the
// episode's own (same config, same seed; the physics is deterministic, so the shadow
// stays the episode's twin) and returns the expert's actions for the shadow's state,
// whatever the chunk says. The expert may be another task's (same scene, other goal).
class ShadowExpertPolicy : public guard::testing::TinyLoopPolicy {
 public:
  ShadowExpertPolicy(const guard::rollout::RolloutConfig& cfg, int global_index, const std::string& expert_task)
      : TinyLoopPolicy(5), shadow_(guard::rollout::episode_env_config(cfg, global_index)),
        expert_(guard::sim::make_expert(expert_task)) {
    shadow_.reset(guard::rollout::reset_seed(cfg, global_index));
    expert_->reset();
  }
  std::vector<guard::sim::Action> to_env_actions(const at::Tensor&, int n) override {
    std::vector<guard::sim::Action> out;
    for (int i = 0; i < n; ++i) {
      out.push_back(expert_->act(shadow_.world_state()));
      shadow_.step(out.back());
    }
    return out;
  }

 private:
  guard::sim::Env shadow_;
  std::unique_ptr<guard::sim::Expert> expert_;
};

}  // namespace

// Each phase of failure_phase() from hand-set episodes, in the documented order of checks,
// and the per-skill counts (hand count: pick_place 3 failures of 4, two_step 2 of 2).
TEST(PolicyEvalFailurePhases, EachPhaseFromHandSetEpisodes) {
  using guard::rollout::failure_phase;
  const auto& pp = guard::sim::find_task("goal_put_red_bowl");
  const auto& push = guard::sim::find_task("goal_push_green");
  const auto& plates = guard::sim::find_task("goal_plates_red_green");
  const auto& drawer = guard::sim::find_task("goal_drawer_blue");
  const auto& button = guard::sim::find_task("goal_press_button");
  guard::rollout::PlainEpisode e;
  e.subgoals_ever = {false};
  EXPECT_EQ(failure_phase(pp, e), "named cube never touched");
  e.named_touched = true;
  EXPECT_EQ(failure_phase(pp, e), "touched, never grasped");
  EXPECT_EQ(failure_phase(push, e), "pushed, not on the target");  // a push needs no grasp
  e.named_grasped = true;
  EXPECT_EQ(failure_phase(pp, e), "grasped, never lifted");
  e.named_lifted = true;
  EXPECT_EQ(failure_phase(pp, e), "lifted, not placed");
  e.first_grasped = static_cast<int>(guard::sim::Object::kBlueCube);  // before the named cube's progress
  EXPECT_EQ(failure_phase(pp, e), "another object grasped first");
  e.first_grasped = static_cast<int>(guard::sim::Object::kRedCube);
  EXPECT_EQ(failure_phase(pp, e), "lifted, not placed");
  EXPECT_EQ(failure_phase(button, e), "goal not reached");
  e.subgoals_ever = {false, false};
  EXPECT_EQ(failure_phase(drawer, e), "first step never met");  // the drawer was never opened
  EXPECT_EQ(failure_phase(plates, e), "lifted, not placed");  // plates: the red cube comes first
  e.first_grasped = static_cast<int>(guard::sim::Object::kGreenCube);
  EXPECT_EQ(failure_phase(plates, e), "another object grasped first");
  e.subgoals_ever = {true, false};
  EXPECT_EQ(failure_phase(plates, e), "first step met, second not");
  e.wrong_object = true;
  EXPECT_EQ(failure_phase(plates, e), "wrong object at a goal");
  e.success = true;
  EXPECT_EQ(failure_phase(plates, e), "");
  // every phase returned is listed, once
  const auto& all = guard::rollout::failure_phases();
  EXPECT_EQ(all.size(), 10u);
  EXPECT_EQ(std::set<std::string>(all.begin(), all.end()).size(), all.size());

  guard::rollout::PolicyEvalResult res;
  auto add = [&](const std::string& task, bool success, bool touched, bool grasped, std::vector<bool> ever) {
    guard::rollout::EpisodeOutcome o;
    o.task = task;
    o.episode.success = success;
    o.episode.named_touched = touched;
    o.episode.named_grasped = grasped;
    o.episode.subgoals_ever = std::move(ever);
    res.outcomes.push_back(o);
  };
  add("goal_put_red_bowl", false, false, false, {false});
  add("goal_put_green_bowl", false, true, false, {false});
  add("goal_put_blue_bowl", false, true, false, {false});
  add("goal_put_blue_bowl", true, true, true, {true});
  add("goal_plates_red_green", false, true, true, {true, false});
  add("goal_drawer_red", false, false, false, {false, false});
  const auto j = res.failure_phases_json();
  EXPECT_EQ(j.at("skill_order"), nlohmann::json::array({"pick_place", "two_step"}));
  const auto& p = j.at("by_skill").at("pick_place");
  EXPECT_EQ(p.at("failures").get<int>(), 3);
  EXPECT_EQ(p.at("named cube never touched").get<int>(), 1);
  EXPECT_EQ(p.at("touched, never grasped").get<int>(), 2);
  EXPECT_EQ(p.at("lifted, not placed").get<int>(), 0);
  const auto& t = j.at("by_skill").at("two_step");
  EXPECT_EQ(t.at("failures").get<int>(), 2);
  EXPECT_EQ(t.at("first step met, second not").get<int>(), 1);
  EXPECT_EQ(t.at("first step never met").get<int>(), 1);
  EXPECT_EQ(j.at("all").at("failures").get<int>(), 5);
  int sum = 0;
  for (const auto& ph : all) sum += j.at("all").at(ph).get<int>();
  EXPECT_EQ(sum, 5);
  const auto md = res.to_markdown();
  EXPECT_NE(md.find("| skill | failures | first step met, second not | first step never met | named cube never touched | "
                    "touched, never grasped |"),
            std::string::npos);  // only the phases that occur, in failure_phases() order
  EXPECT_NE(md.find("| `pick_place` | 3 | 0 | 0 | 1 | 2 |"), std::string::npos);
}

// The flags behind the phases, measured in the closed loop: a scripted expert driven through
// run_plain_episode succeeds with the named cube touched, grasped and lifted; cut short by
// --horizon-scale, its episodes stop at phases that never go backwards as the limit grows,
// and each cut's flags equal those of the expert run directly in the simulator for as many
// steps (a second code path); the expert of another colour's task ends on a wrong object.
TEST(PolicyEvalFailurePhases, ScriptedExpertThroughTheClosedLoop) {
  guard::rollout::RolloutConfig cfg;
  cfg.tasks = {"goal_put_red_bowl"};
  cfg.episodes_per_task = 1;
  cfg.seed = 3;
  const auto& task = guard::sim::find_task("goal_put_red_bowl");
  {
    ShadowExpertPolicy expert(cfg, 0, "goal_put_red_bowl");
    const auto e = guard::rollout::run_plain_episode(expert, cfg, 0);
    ASSERT_TRUE(e.success);
    EXPECT_TRUE(e.named_touched && e.named_grasped && e.named_lifted);
    EXPECT_EQ(e.first_grasped, static_cast<int>(guard::sim::Object::kRedCube));
    EXPECT_EQ(guard::rollout::failure_phase(task, e), "");
  }
  const auto& phases = guard::rollout::failure_phases();
  auto rank = [&](const std::string& p) { return std::find(phases.begin(), phases.end(), p) - phases.begin(); };
  std::set<std::string> seen;
  std::ptrdiff_t last = -1;
  for (double scale : {0.05, 0.1, 0.15, 0.2, 0.3, 0.4}) {
    cfg.horizon_scale = scale;
    ShadowExpertPolicy expert(cfg, 0, "goal_put_red_bowl");
    const auto e = guard::rollout::run_plain_episode(expert, cfg, 0);
    // the direct path: the same expert in its own Env for e.length steps
    guard::sim::Env env(guard::rollout::episode_env_config(cfg, 0));
    env.reset(guard::rollout::reset_seed(cfg, 0));
    auto direct = guard::sim::make_expert("goal_put_red_bowl");
    direct->reset();
    bool touched = false, grasped = false, lifted = false;
    double z0 = 0;
    for (int s = 0; s < e.length; ++s) {
      env.step(direct->act(env.world_state()));
      const auto& c = env.world_state().objects[0];
      if (s == 0) z0 = c.pos[2];
      touched = touched || c.touching_left || c.touching_right;
      grasped = grasped || (c.touching_left && c.touching_right);
      lifted = lifted || c.pos[2] > z0 + 0.02;
    }
    EXPECT_EQ(e.named_touched, touched) << scale;
    EXPECT_EQ(e.named_grasped, grasped) << scale;
    EXPECT_EQ(e.named_lifted, lifted) << scale;
    const auto ph = guard::rollout::failure_phase(task, e);
    seen.insert(ph);
    if (!ph.empty()) {
      EXPECT_GE(rank(ph), last) << scale << ": " << ph;
      last = rank(ph);
    } else {
      last = static_cast<std::ptrdiff_t>(phases.size());
    }
  }
  EXPECT_TRUE(seen.count("named cube never touched"));
  EXPECT_GE(seen.size(), 3u);  // the cuts stop at several phases
  cfg.horizon_scale = 1;
  ShadowExpertPolicy other(cfg, 0, "goal_put_green_bowl");  // the green cube's expert, on the red cube's task
  const auto e = guard::rollout::run_plain_episode(other, cfg, 0);
  EXPECT_FALSE(e.success);
  EXPECT_TRUE(e.wrong_object);
  EXPECT_EQ(e.first_grasped, static_cast<int>(guard::sim::Object::kGreenCube));
  EXPECT_EQ(guard::rollout::failure_phase(task, e), "wrong object at a goal");
}

// The handover of a takeover episode: a multiple of the actions per chunk in the range, the
// same for the same seed, and every allowed step about equally often (20000 seeds over 15
// steps: each count within 20 % of the mean, 5 binomial standard deviations).
TEST(Takeover, HandoverStepIsUniformOverWholeChunksInTheRange) {
  const guard::rollout::TakeoverOptions o{5, 120};
  std::map<int, int> counts;
  for (std::uint64_t s = 0; s < 20000; ++s) {
    const int h = guard::rollout::takeover_step(s, o, 8);
    ASSERT_EQ(h % 8, 0) << h;
    ASSERT_GE(h, 8);
    ASSERT_LE(h, 120);
    ASSERT_EQ(h, guard::rollout::takeover_step(s, o, 8));
    ++counts[h];
  }
  ASSERT_EQ(counts.size(), 15u);  // 8, 16, ..., 120
  for (const auto& [h, n] : counts) EXPECT_NEAR(n, 20000.0 / 15, 0.2 * 20000.0 / 15) << h;
  EXPECT_EQ(guard::rollout::takeover_step(3, {16, 16}, 4), 16);
  EXPECT_THROW(guard::rollout::takeover_step(3, {5, 7}, 4), std::invalid_argument);  // no multiple of 4 in [5, 7]
  EXPECT_THROW(guard::rollout::takeover_step(3, {-1, 8}, 4), std::invalid_argument);
}

// The policy's lead is the evaluation loop: with the handover past the step limit it ends the
// episode exactly where run_plain_episode ends it (same length, same final tcp and grip); with
// a handover at 20 steps the lead executes two chunks and the expert records the rest.
TEST_F(RolloutTest, PolicyLeadIsThePlainLoopUntilTheHandover) {
  const auto cfg = tiny_config();
  for (int i : {0, 2}) {
    const auto e = guard::rollout::run_plain_episode(*policy_, cfg, i);
    guard::sim::Env env(guard::rollout::episode_env_config(cfg, i));
    auto expert = guard::sim::make_expert(env.task_id());
    const auto lead = guard::rollout::policy_lead(*policy_, {100000, 100000});
    const auto ep = guard::sim::run_takeover_episode(env, *expert, guard::rollout::reset_seed(cfg, i), lead);
    EXPECT_TRUE(ep.lead_ended);
    EXPECT_EQ(ep.handover, e.length) << i;
    EXPECT_EQ(env.steps(), e.length) << i;
    EXPECT_EQ(env.success(), e.success) << i;
    EXPECT_EQ(env.world_state().tcp_pos, e.end_state.tcp_pos) << i;
    EXPECT_EQ(env.world_state().gripper_opening, e.end_state.gripper_opening) << i;

    auto expert2 = guard::sim::make_expert(env.task_id());
    const auto ep2 = guard::sim::run_takeover_episode(env, *expert2, guard::rollout::reset_seed(cfg, i),
                                                      guard::rollout::policy_lead(*policy_, {20, 20}));
    ASSERT_GT(e.length, 20);
    EXPECT_EQ(ep2.handover, 20);
    EXPECT_FALSE(ep2.lead_ended);
    EXPECT_EQ(static_cast<int>(ep2.actions.size()), env.steps() - 20);
  }
  const auto j = nlohmann::json::parse(guard::rollout::policy_lead_json(*policy_, {20, 40}));
  EXPECT_EQ(j["policy"], "tiny-loop-3");
  EXPECT_EQ(j["gripper"], "continuous");
  EXPECT_EQ(j["n_action_steps"], policy_->n_action_steps());
  EXPECT_EQ(j["handover"], nlohmann::json::array({20, 40}));
  EXPECT_THROW(guard::rollout::policy_lead(*policy_, {11, 19}), std::invalid_argument);  // 10 actions per chunk
}
