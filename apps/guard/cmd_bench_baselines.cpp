// guard bench baselines: fit, calibration and scoring time of every competing
// failure detector (and GUARD through its adapter) on one synthetic rollout set
// shaped like SmolVLA's streams (960-d prefix embedding, expert width 720, K = 10
// flow steps, chunk horizon 50). Published settings are used except where a cap is
// printed (epochs, RND widths): the JSON lists every method's config and the
// seconds per epoch, so a full-length fit can be extrapolated.
#include <ATen/Parallel.h>

#include <chrono>
#include <ctime>
#include <cstdio>
#include <memory>
#include <nlohmann/json.hpp>
#include <string>
#include <vector>

#include "command.h"
#include "guard/baselines/failure_scorer.h"
#include "guard/testing/synthetic_features.h"

namespace {

struct Options {
  int episodes = 500;
  int min_steps = 20, max_steps = 40;
  int embed_dim = 960, width = 720, flow_steps = 10, horizon = 50, samples = 8, execution_horizon = 25;
  int epochs_cap = 20;   // SAFE (published 1000), LogpZO (200), FIPER (100 max) epochs
  int rnd_width_div = 8; // FIPER RND widths divided by this (published 1024/2048/4096)
  int threads = 0;
  std::string methods;   // comma list; empty = all
  std::uint64_t seed = 0;
  bool json = false;
};

double seconds_since(std::chrono::steady_clock::time_point a) {
  return std::chrono::duration<double>(std::chrono::steady_clock::now() - a).count();
}

// CPU seconds of this process (all threads): robust to other jobs sharing the machine.
double cpu_seconds() {
  timespec ts{};
  clock_gettime(CLOCK_PROCESS_CPUTIME_ID, &ts);
  return static_cast<double>(ts.tv_sec) + 1e-9 * static_cast<double>(ts.tv_nsec);
}

std::vector<std::size_t> span(std::size_t a, std::size_t b) {
  std::vector<std::size_t> v;
  for (auto i = a; i < b; ++i) v.push_back(i);
  return v;
}

// The benchmark's configuration of each method: published values, with the caps of `o`.
nlohmann::json bench_config(const std::string& m, const Options& o) {
  const int cap = o.epochs_cap;
  if (m == "safe_mlp" || m == "safe_lstm") return {{"epochs", std::min(cap, 1000)}};
  if (m == "logpzo") return {{"epochs", std::min(cap, 200)}};
  if (m == "fiper") {
    const int d = o.rnd_width_div;
    return {{"max_epochs", std::min(cap, 100)},
            {"target_hidden", {1024 / d, 2048 / d, 4096 / d}},
            {"predictor_hidden", {1024 / d, 2048 / d, 4096 / d, 4096 / d}},
            {"rnd_out", 512 / d}};
  }
  if (m == "guard") return {{"max_epochs", std::min(cap, 60)}};
  return nlohmann::json::object();
}

void run(const Options& o) {
  if (o.threads > 0) at::set_num_threads(o.threads);
  guard::baselines::SyntheticConfig sc;
  sc.n_rollouts = o.episodes;
  sc.min_steps = o.min_steps;
  sc.max_steps = o.max_steps;
  sc.embed_dim = o.embed_dim;
  sc.width = o.width;
  sc.flow_steps = o.flow_steps;
  sc.horizon = o.horizon;
  sc.samples = o.samples;
  sc.execution_horizon = o.execution_horizon;
  sc.pool_pre_velocity = true;  // (K, W), as guard rollout records it
  sc.seed = o.seed;
  auto t0 = std::chrono::steady_clock::now();
  const double g0 = cpu_seconds();
  const auto set = guard::baselines::make_synthetic_rollouts(sc);
  const double gen_s = seconds_since(t0), gen_cpu = cpu_seconds() - g0;
  const std::size_t n = set.size(), n_train = n * 6 / 10, n_cal = n * 2 / 10;
  const auto train = span(0, n_train), calib = span(n_train, n_train + n_cal), test = span(n_train + n_cal, n);
  std::size_t test_steps = 0, train_steps = 0;
  for (auto i : test) test_steps += set.rollouts[i].length();
  for (auto i : train) train_steps += set.rollouts[i].length();

  std::vector<std::string> methods;
  if (o.methods.empty()) methods = guard::baselines::scorer_methods();
  else {
    std::size_t a = 0;
    while (a <= o.methods.size()) {
      const auto b = o.methods.find(',', a);
      methods.push_back(o.methods.substr(a, b == std::string::npos ? std::string::npos : b - a));
      if (b == std::string::npos) break;
      a = b + 1;
    }
  }
  nlohmann::json out = {{"benchmark", "baselines"},
                        {"episodes", n},
                        {"train", n_train},
                        {"calibration", n_cal},
                        {"test", test.size()},
                        {"train_steps", train_steps},
                        {"test_steps", test_steps},
                        {"embed_dim", o.embed_dim},
                        {"pre_velocity", {o.flow_steps, o.width}},
                        {"samples", o.samples},
                        {"horizon", o.horizon},
                        {"execution_horizon", o.execution_horizon},
                        {"threads", at::get_num_threads()},
                        {"epochs_cap", o.epochs_cap},
                        {"rnd_width_div", o.rnd_width_div},
                        {"generate_s", gen_s},
                        {"generate_cpu_s", gen_cpu},
                        {"note", "wall seconds (_s) share the machine with other jobs; _cpu_s is this process's CPU time"},
                        {"methods", nlohmann::json::array()}};
  for (const auto& m : methods) {
    auto s = guard::baselines::make_scorer(m, bench_config(m, o));
    t0 = std::chrono::steady_clock::now();
    double c0 = cpu_seconds();
    s->fit(set, train);
    const double fit_s = seconds_since(t0), fit_cpu = cpu_seconds() - c0;
    t0 = std::chrono::steady_clock::now();
    c0 = cpu_seconds();
    s->calibrate(set, calib);
    const double cal_s = seconds_since(t0), cal_cpu = cpu_seconds() - c0;
    t0 = std::chrono::steady_clock::now();
    c0 = cpu_seconds();
    const auto ev = guard::baselines::evaluate_scorer(*s, set, test);
    const double score_s = seconds_since(t0), score_cpu = cpu_seconds() - c0;
    const auto cfg = s->config();
    int epochs = 0;
    for (const char* k : {"epochs", "max_epochs"})
      if (cfg.contains(k)) epochs = cfg.at(k).get<int>();
    nlohmann::json r = {{"method", m},
                        {"config", cfg},
                        {"fit_s", fit_s},
                        {"calibrate_s", cal_s},
                        {"score_s", score_s},
                        {"score_us_per_step", 1e6 * score_s / static_cast<double>(test_steps)},
                        {"fit_cpu_s", fit_cpu},
                        {"calibrate_cpu_s", cal_cpu},
                        {"score_cpu_s", score_cpu},
                        {"score_cpu_us_per_step", 1e6 * score_cpu / static_cast<double>(test_steps)},
                        {"roc_auc", ev.roc_auc},
                        {"tpr", ev.tpr},
                        {"tnr", ev.tnr},
                        {"mean_detection_time", ev.mean_detection_time}};
    if (epochs > 0) {
      r["epochs"] = epochs;
      r["fit_cpu_s_per_epoch_upper_bound"] = fit_cpu / epochs;  // includes set-up; early stopping may end sooner
    }
    out["methods"].push_back(r);
    if (!o.json)
      std::fprintf(stderr, "%-14s fit %8.2f s  calibrate %6.2f s  score %6.2f s (%7.1f us/step)  [cpu %.2f/%.2f/%.2f s]  AUC %.3f\n",
                   m.c_str(), fit_s, cal_s, score_s, 1e6 * score_s / static_cast<double>(test_steps), fit_cpu, cal_cpu,
                   score_cpu, ev.roc_auc);
  }
  if (o.json) std::printf("%s\n", out.dump(1).c_str());
  else std::printf("%s\n", out.dump().c_str());
}

void setup(CLI::App& root) {
  auto opts = std::make_shared<Options>();
  auto* cmd = guard_cli::bench_group(root).add_subcommand(
      "baselines", "Fit/calibration/scoring time of every baseline failure detector on a synthetic rollout set");
  cmd->add_option("--episodes", opts->episodes, "Synthetic rollouts (60/20/20 train/calibration/test)")->check(CLI::Range(10, 100000));
  cmd->add_option("--min-steps", opts->min_steps, "Shortest rollout (chunk steps)")->check(CLI::Range(2, 100000));
  cmd->add_option("--max-steps", opts->max_steps, "Longest rollout (chunk steps)")->check(CLI::Range(2, 100000));
  cmd->add_option("--embed-dim", opts->embed_dim, "Prefix embedding width D")->check(guard_cli::Positive);
  cmd->add_option("--width", opts->width, "Expert width W of the pre-velocity features")->check(guard_cli::Positive);
  cmd->add_option("--flow-steps", opts->flow_steps, "Flow steps K")->check(guard_cli::Positive);
  cmd->add_option("--horizon", opts->horizon, "Chunk horizon H")->check(CLI::Range(2, 10000));
  cmd->add_option("--samples", opts->samples, "Sampled chunks B per step")->check(guard_cli::Positive);
  cmd->add_option("--execution-horizon", opts->execution_horizon, "Actions executed per call k (< H)")->check(guard_cli::Positive);
  cmd->add_option("--epochs-cap", opts->epochs_cap, "Cap on SAFE/LogpZO/FIPER/GUARD epochs (published: 1000/200/100/60)")->check(guard_cli::Positive);
  cmd->add_option("--rnd-width-div", opts->rnd_width_div, "Divide FIPER's RND widths (1024/2048/4096) by this")->check(guard_cli::Positive);
  cmd->add_option("--methods", opts->methods, "Comma list of methods (default: all)");
  cmd->add_option("--threads", opts->threads, "libtorch intra-op threads (0: library default)")->check(guard_cli::NonNegative);
  cmd->add_option("--seed", opts->seed, "Seed of the synthetic set");
  cmd->add_flag("--json", opts->json, "Print indented JSON only (no per-method lines on stderr)");
  cmd->callback([opts] {
    if (opts->max_steps < opts->min_steps) throw CLI::ValidationError("--max-steps", "must be >= --min-steps");
    if (opts->execution_horizon >= opts->horizon) throw CLI::ValidationError("--execution-horizon", "must be < --horizon");
    run(*opts);
  });
}

GUARD_REGISTER_COMMAND(setup);

}  // namespace
