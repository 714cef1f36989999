// guard bench monitor: per-step decision latency of the online monitor
// (MonitorState::step: normalise x_t, one classifier pass over the last L steps,
// window mean, conformal threshold, alarm) on seeded random weights and a band
// fitted on synthetic successful rollouts. Default: the paper's largest
// classifier (Transformer, hidden 128, 2 layers, window 20) plus the GRU/LSTM
// choices of the LIBERO variants, one libtorch thread.
#include <ATen/Parallel.h>

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <fstream>
#include <memory>
#include <nlohmann/json.hpp>
#include <numeric>
#include <random>
#include <string>
#include <vector>

#include "command.h"
#include "guard/detect/monitor.h"

namespace {

struct Options {
  std::string model = "all";  // gru | lstm | transformer | all
  int hidden = 128;
  int layers = 2;
  int window = 20;
  int heads = 4;
  int ff_dim = 256;
  int steps = 400;      // monitored steps per episode
  int episodes = 5;     // monitored episodes
  int threads = 1;
  bool json = false;
  std::uint64_t seed = 0;
};

// n synthetic GUARD-like rollouts of T steps (the "guard" stream, F = 7), calibration flags at t in [2, 6].
guard::RolloutSet synthetic(int n, int T, std::uint64_t seed) {
  std::mt19937_64 rng(seed);
  std::normal_distribution<float> g(0.f, 1.f);
  guard::RolloutSet s;
  for (int i = 0; i < n; ++i) {
    guard::RolloutFeatures r;
    r.id = "bench" + std::to_string(i);
    guard::FeatureStream& x = r.streams[guard::streams::kGuard];
    x.step_shape = {7};
    for (int t = 0; t < T; ++t) {
      const float S = 1.f + 0.1f * g(rng), E = 2.f + 0.1f * g(rng);
      for (float v : {S, 1.f + 0.1f * g(rng), E, S / E, 0.7f + 0.02f * g(rng), (t >= 2 && t <= 6) ? 1.f : 0.f, 0.f})
        x.data.push_back(v);
    }
    guard::calibration_from_feature(r, guard::streams::kGuard, 5);
    s.rollouts.push_back(std::move(r));
  }
  return s;
}

nlohmann::json bench_one(const guard::ClassifierConfig& mc, int window, const Options& o) {
  // detector: seeded random classifier, normaliser and band from synthetic successes
  const auto cal = synthetic(12, 60, o.seed + 1);
  std::vector<std::size_t> idx(cal.size());
  std::iota(idx.begin(), idx.end(), 0);
  guard::Classifier clf(mc, o.seed);
  const std::string stream = guard::streams::kGuard;
  const auto norm = guard::FeatureNormalizer::fit(cal, idx, stream);
  std::vector<guard::ScoreCurve> curves;
  for (const auto& r : cal.rollouts)
    curves.push_back({guard::dense_scores(clf, norm, window, r, stream).q, guard::post_calibration_start(r.calib)});
  guard::WindowConfig wc;
  wc.length = window;
  const guard::Detector det(clf, norm, wc, guard::FeatureLayout{}, guard::FunctionalConformalBand::fit(curves, {}),
                            0.1, static_cast<std::size_t>(o.steps));

  const auto run = synthetic(o.episodes, o.steps, o.seed + 2);
  guard::MonitorState mon(det);
  std::vector<double> ms;
  ms.reserve(static_cast<std::size_t>(o.episodes * o.steps));
  std::size_t alarms = 0;
  for (const auto& r : run.rollouts) {
    const guard::FeatureStream& x = r.stream(stream);  // (T, 7)
    mon.reset();
    for (std::size_t t = 0; t < x.length(); ++t) {
      const auto a = std::chrono::steady_clock::now();
      const auto out = mon.step(x.step(t));
      const auto b = std::chrono::steady_clock::now();
      alarms += out.alarm;
      if (t >= static_cast<std::size_t>(window)) ms.push_back(std::chrono::duration<double, std::milli>(b - a).count());
    }
  }
  std::sort(ms.begin(), ms.end());
  auto pct = [&](double p) { return ms[std::min(ms.size() - 1, static_cast<std::size_t>(p * (ms.size() - 1) + 0.5))]; };
  const double mean = std::accumulate(ms.begin(), ms.end(), 0.0) / static_cast<double>(ms.size());
  nlohmann::json j = {{"model", guard::to_string(mc.type)},
                      {"hidden", mc.hidden},
                      {"layers", mc.layers},
                      {"window", window},
                      {"timed_steps", ms.size()},
                      {"median_ms", pct(0.5)},
                      {"p90_ms", pct(0.9)},
                      {"p99_ms", pct(0.99)},
                      {"max_ms", ms.back()},
                      {"mean_ms", mean},
                      {"meets_1ms_goal", pct(0.5) <= 1.0},
                      {"alarm_steps", alarms}};
  if (mc.type == guard::ClassifierType::kTransformer) {
    j["heads"] = mc.heads;
    j["ff_dim"] = mc.ff_dim;
  }
  return j;
}

// 1-minute load average (other processes inflate the latency tail on a shared machine).
double load_average() {
  std::ifstream in("/proc/loadavg");
  double l = -1.0;
  in >> l;
  return l;
}

void run(const Options& o) {
  at::set_num_threads(o.threads);
  std::vector<std::pair<guard::ClassifierConfig, int>> configs;
  auto make = [&](guard::ClassifierType type, int hidden, int layers, int window) {
    guard::ClassifierConfig mc;
    mc.type = type;
    mc.hidden = hidden;
    mc.layers = layers;
    mc.heads = o.heads;
    mc.ff_dim = o.ff_dim;
    mc.max_len = std::max(64, window);
    mc.dropout = 0.1;
    configs.emplace_back(mc, window);
  };
  if (o.model == "all") {
    make(guard::ClassifierType::kTransformer, 128, 2, 20);  // largest in the paper's search (goal <= 1 ms)
    make(guard::ClassifierType::kLSTM, 64, 1, 20);          // Pi0-LIBERO best
    make(guard::ClassifierType::kGRU, 64, 1, 20);           // SmolVLA-LIBERO best
    make(guard::ClassifierType::kLSTM, 128, 1, 6);          // SmolVLA-Meta-World best
  } else {
    make(guard::parse_classifier_type(o.model), o.hidden, o.layers, o.window);
  }
  nlohmann::json runs = nlohmann::json::array();
  for (const auto& [mc, w] : configs) runs.push_back(bench_one(mc, w, o));
  nlohmann::json out = {{"benchmark", "monitor_step"},
                        {"loadavg_1min", load_average()},
                        {"threads", at::get_num_threads()},
                        {"episodes", o.episodes},
                        {"steps_per_episode", o.steps},
                        {"note", "per-step latency of MonitorState::step after the window has filled; seeded random weights"},
                        {"runs", runs}};
  if (o.json) {
    std::printf("%s\n", out.dump(2).c_str());
    return;
  }
  std::printf("%-12s %6s %6s %6s %10s %10s %10s\n", "model", "hidden", "layers", "window", "median_ms", "p99_ms", "max_ms");
  for (const auto& r : runs)
    std::printf("%-12s %6d %6d %6d %10.4f %10.4f %10.4f\n", r["model"].get<std::string>().c_str(), r["hidden"].get<int>(),
                r["layers"].get<int>(), r["window"].get<int>(), r["median_ms"].get<double>(), r["p99_ms"].get<double>(),
                r["max_ms"].get<double>());
}

void setup(CLI::App& root) {
  auto opts = std::make_shared<Options>();
  auto* cmd = guard_cli::bench_group(root).add_subcommand(
      "monitor", "Per-step decision latency of the online failure monitor (MonitorState::step)");
  cmd->add_option("--model", opts->model, "gru | lstm | transformer | all (the paper's configurations)");
  cmd->add_option("--hidden", opts->hidden, "Hidden width (single model)")->check(guard_cli::Positive);
  cmd->add_option("--layers", opts->layers, "Layers (single model)")->check(guard_cli::Positive);
  cmd->add_option("--window", opts->window, "Window length L (single model)")->check(guard_cli::Positive);
  cmd->add_option("--heads", opts->heads, "Transformer heads")->check(guard_cli::Positive);
  cmd->add_option("--ff-dim", opts->ff_dim, "Transformer feed-forward width")->check(guard_cli::Positive);
  cmd->add_option("--steps", opts->steps, "Steps per monitored episode")->check(CLI::Range(30, 1000000));
  cmd->add_option("--episodes", opts->episodes, "Monitored episodes")->check(guard_cli::Positive);
  cmd->add_option("--threads", opts->threads, "libtorch intra-op threads")->check(guard_cli::Positive);
  cmd->add_option("--seed", opts->seed, "Seed of the random weights and synthetic streams");
  cmd->add_flag("--json", opts->json, "Print JSON instead of a table");
  cmd->callback([opts] { run(*opts); });
}

GUARD_REGISTER_COMMAND(setup);

}  // namespace
