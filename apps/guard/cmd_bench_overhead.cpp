// guard bench overhead: wall-clock cost of GUARD next to plain action
// generation, measured side by side in one run on a head shaped like
// SmolVLA's action expert (random weights).
//
// "plain" = the expert's K-step Euler sampling without autograd; "guard" =
// the same sampling with autograd through the saliency steps, the saliency
// backward pass, the counterfactual selection/ablation and the batched probe.
// The floor of the ratio is (sampling + one backward + one batch-4 step) /
// sampling.
#include <ATen/Parallel.h>
#include <torch/torch.h>

#include <algorithm>
#include <chrono>
#include <fstream>
#include <stdexcept>
#include <memory>
#include <cstdio>
#include <nlohmann/json.hpp>
#include <string>
#include <vector>

#include "command.h"
#include "guard/core/flow_sampler.h"
#include "guard/core/timing.h"
#include "guard/policies/pi0/flops.h"
#include "guard/policies/pi0/overhead.h"
#include "guard/policies/smolvla/expert.h"
#include "guard/policies/smolvla/overhead.h"
#include "guard/probe/ablation.h"
#include "guard/probe/counterfactual_probe.h"
#include "guard/probe/guard_probe.h"
#include "guard/detect/detector_bundle.h"
#include "guard/rollout/loop_timing.h"
#include "guard/rollout/rollout_config.h"
#include "guard/rollout/loop_policy_loader.h"
#include "guard/sim/tasks.h"

namespace {

struct Options {
  int reps = 3;
  int threads = 0;  // 0: keep libtorch's default
  int steps = 10;
  int n_cameras = 2;
  int n_language = 48;
  bool json = false;
  std::uint64_t seed = 0;
  std::string policy = "expert";  // expert | smolvla-shaped | small | pi0-shaped | pi0-small
  int pi0_vision_layers = 0;      // pi0-shaped: SigLIP depth (0: the real 27)
  int pi0_gemma_layers = 0;       // pi0-shaped: prefix and expert depth (0: the real 18)
  std::string pi0_saliency = "both";  // pi0-*: saliency through all steps, the last one, or both
  bool cameras_given = false;     // --cameras on the command line (pi0-shaped defaults to Pi0's 3)
  // --async: the closed loop instead (plain vs GUARD synchronous vs asynchronous)
  bool async = false;
  std::string loop_policy = GUARD_DEFAULT_POLICY_DIR;
  std::string loop_tasks = "press_button,pick_place_plate";
  int loop_episodes = 2;
  double control_hz = 10.0;
  std::string detector;  // a fit-detector folder; empty: an untrained detector of the usual size (same cost)
};

// A detector that costs what a fitted one costs (GRU, 2 layers of 64, window 8) for timing.
std::unique_ptr<guard::DetectorBundle> timing_detector(const guard::ProbeConfig& probe, int n_action_steps) {
  guard::ClassifierConfig mc;
  mc.type = guard::ClassifierType::kGRU;
  mc.n_features = 7;
  mc.hidden = 64;
  mc.layers = 2;
  guard::Classifier c(mc, 1);
  guard::FeatureNormalizer norm;
  norm.mean.assign(7, 0.0f);
  norm.scale.assign(7, 1.0f);
  guard::WindowConfig w;
  w.length = 8;
  w.per_episode = 8;
  std::vector<guard::ScoreCurve> curves = {{std::vector<double>(40, 0.4), 2}, {std::vector<double>(40, 0.6), 2}};
  guard::Detector det(c, norm, w, guard::FeatureLayout{}, guard::FunctionalConformalBand::fit(curves, {}), 0.1, 40);
  return std::make_unique<guard::DetectorBundle>(guard::DetectorBundle{det, probe, "", n_action_steps, "{}", "timing", ""});
}

void run_loop(const Options& o) {
  at::set_num_threads(o.threads > 0 ? o.threads : 1);
  auto policy = guard::rollout::load_loop_policy(o.loop_policy, guard::rollout::kTabletopNActionSteps);
  guard::rollout::RolloutConfig cfg;
  cfg.tasks = guard::sim::resolve_task_list(o.loop_tasks);
  cfg.episodes_per_task = (o.loop_episodes + static_cast<int>(cfg.tasks.size()) - 1) / static_cast<int>(cfg.tasks.size());
  cfg.seed = o.seed;
  cfg.probe.calib_start = guard::rollout::kTabletopCalibStart;
  cfg.probe.calib_end = guard::rollout::kTabletopCalibEnd;
  cfg.probe.n_flow_steps = policy->n_flow_steps();
  std::unique_ptr<guard::DetectorBundle> bundle;
  if (!o.detector.empty()) bundle = std::make_unique<guard::DetectorBundle>(guard::load_detector_bundle(o.detector));
  else bundle = timing_detector(cfg.probe, policy->n_action_steps());
  const int n = std::min(o.loop_episodes * static_cast<int>(cfg.tasks.size()), cfg.total_episodes());
  nlohmann::json rows = nlohmann::json::array();
  const double period_ms = o.control_hz > 0 ? 1000.0 / o.control_hz : 0.0;
  std::vector<double> periods = {0.0};
  if (period_ms > 0) periods.push_back(period_ms);
  for (double period : periods) {
    double plain_ms = 0;
    std::vector<int> plain_lengths;
    for (auto mode : {guard::rollout::LoopMonitor::kNone, guard::rollout::LoopMonitor::kSync, guard::rollout::LoopMonitor::kAsync}) {
      std::fprintf(stderr, "bench overhead --async: %s, %s ...\n", guard::rollout::loop_monitor_name(mode),
                   period > 0 ? "paced" : "unpaced");
      const auto t = guard::rollout::time_loop(*policy, cfg, n, bundle.get(), mode, period);
      if (mode == guard::rollout::LoopMonitor::kNone) {
        plain_ms = t.wall_ms;
        plain_lengths = t.lengths;
      }
      rows.push_back({{"mode", guard::rollout::loop_monitor_name(mode)},
                      {"action_period_ms", period},
                      {"episodes", t.episodes},
                      {"chunk_steps", t.chunk_steps},
                      {"wall_s", t.wall_ms / 1000.0},
                      {"ms_per_chunk", t.wall_ms / std::max(1, t.chunk_steps)},
                      {"ratio_vs_plain", t.wall_ms / plain_ms},
                      {"waits", t.waits},
                      {"waited_ms_per_chunk", t.waited_ms / std::max(1, t.chunk_steps)},
                      {"late_ms_per_chunk", t.late_ms / std::max(1, t.chunk_steps)},
                      {"same_episodes_as_plain", t.lengths == plain_lengths}});
    }
  }
  nlohmann::json out = {{"loop", rows},
                        {"policy", o.loop_policy},
                        {"tasks", o.loop_tasks},
                        {"n_action_steps", policy->n_action_steps()},
                        {"n_flow_steps", policy->n_flow_steps()},
                        {"control_hz", o.control_hz},
                        {"threads", at::get_num_threads()},
                        {"detector", o.detector.empty() ? "untrained GRU 2x64, window 8 (timing only)" : o.detector}};
  if (o.json) {
    std::printf("%s\n", out.dump(2).c_str());
    return;
  }
  std::printf("| loop | pacing | chunk steps | ms per chunk | ratio vs plain | waits | waited ms per chunk | late ms per chunk | same episodes |\n");
  std::printf("|---|---|---|---|---|---|---|---|---|\n");
  for (const auto& r : rows)
    std::printf("| %s | %s | %d | %.1f | %.2fx | %d | %.1f | %.1f | %s |\n", r["mode"].get<std::string>().c_str(),
                r["action_period_ms"].get<double>() > 0 ? ("actions at " + std::to_string(static_cast<int>(o.control_hz)) + " Hz").c_str() : "simulator speed",
                r["chunk_steps"].get<int>(), r["ms_per_chunk"].get<double>(), r["ratio_vs_plain"].get<double>(),
                r["waits"].get<int>(), r["waited_ms_per_chunk"].get<double>(), r["late_ms_per_chunk"].get<double>(),
                r["same_episodes_as_plain"].get<bool>() ? "yes" : "no");
}

// Full action generation (vision + VLM prefix + K expert steps) of a SmolVLA
// model with random weights, with and without GUARD, for saliency_steps all and 1.
void run_policy(const Options& o) {
  if (o.threads > 0) at::set_num_threads(o.threads);
  torch::NoGradGuard outer_no_grad;
  auto cfg = o.policy == "small" ? guard::smolvla::SmolVLAConfig::tiny() : guard::smolvla::SmolVLAConfig::smolvla_base(o.n_cameras);
  cfg.num_steps = o.steps;
  guard::smolvla::SmolVLA policy(cfg, o.seed);
  const auto inputs = guard::smolvla::random_prefix_inputs(cfg, std::min<std::int64_t>(o.n_language, cfg.tokenizer_max_length), o.seed + 1);
  const nlohmann::json runs = guard::smolvla::time_saliency_settings(policy, inputs, o.reps, o.seed + 2);
  nlohmann::json out = {{"policy", o.policy},
                        {"parameters", policy.parameter_count()},
                        {"plain_ms", runs[0]["plain_ms"]},
                        {"guard_ms", runs[0]["guard_ms"]},
                        {"ratio", runs[0]["ratio"]},
                        {"flop_ratio", runs[0]["flop_ratio"]},
                        {"saliency_steps", "all"},
                        {"runs", runs},
                        {"threads", at::get_num_threads()},
                        {"blas", guard::active_blas()},
                        {"reps", o.reps}};
  if (o.json) {
    std::printf("%s\n", out.dump(2).c_str());
    return;
  }
  std::printf("GUARD overhead, full action generation of %s (%lld parameters; %s BLAS, %d thread(s))\n",
              o.policy.c_str(), static_cast<long long>(policy.parameter_count()), out["blas"].get<std::string>().c_str(),
              at::get_num_threads());
  for (const auto& r : runs)
    std::printf("  saliency steps %-5s prefix %8.1f ms  plain %8.1f ms  GUARD %8.1f ms  wall ratio %.2fx  FLOP ratio %.2fx\n",
                r["saliency_steps"].dump().c_str(), r["prefix_ms"].get<double>(), r["plain_ms"].get<double>(),
                r["guard_ms"].get<double>(), r["ratio"].get<double>(), r["flop_ratio"].get<double>());
}

// MemAvailable of /proc/meminfo in bytes (-1 when unknown).
std::int64_t available_memory() {
  std::ifstream f("/proc/meminfo");
  std::string key;
  std::int64_t kb = 0;
  std::string unit;
  while (f >> key >> kb >> unit)
    if (key == "MemAvailable:") return kb * 1024;
  return -1;
}

// Full action generation of a Pi0 with random weights (pi0-shaped: the real
// dimensions, 3 cameras, prefix 816, optionally with fewer layers; pi0-small:
// the test config), with and without GUARD, for saliency_steps all and 1.
void run_pi0(const Options& o) {
  if (o.threads > 0) at::set_num_threads(o.threads);
  torch::NoGradGuard outer_no_grad;
  auto cfg = o.policy == "pi0-small" ? guard::pi0::Pi0Config::tiny() : guard::pi0::Pi0Config::pi0_base(o.cameras_given ? o.n_cameras : 3);
  cfg.num_steps = o.steps;
  if (o.pi0_vision_layers > 0) cfg.vision.n_layers = o.pi0_vision_layers;
  if (o.pi0_gemma_layers > 0) cfg.text.n_layers = cfg.expert.n_layers = o.pi0_gemma_layers;
  const auto need = guard::pi0::pi0_memory_estimate(cfg);
  const auto have = available_memory();
  if (have > 0 && need > have)
    throw std::runtime_error("bench overhead --policy " + o.policy + ": needs about " + std::to_string(need >> 20) +
                             " MiB (float32 weights " + std::to_string((4 * guard::pi0::pi0_parameter_count(cfg).total()) >> 20) +
                             " MiB), " + std::to_string(have >> 20) +
                             " MiB available; use --pi0-vision-layers / --pi0-gemma-layers for a shallower model");
  guard::pi0::Pi0 policy(cfg, o.seed);
  const auto inputs = guard::pi0::random_pi0_inputs(cfg, std::min<std::int64_t>(o.n_language, cfg.tokenizer_max_length), o.seed + 1);
  nlohmann::json runs = nlohmann::json::array();
  std::vector<int> settings;
  if (o.pi0_saliency != "1") settings.push_back(0);
  if (o.pi0_saliency != "all") settings.push_back(1);
  for (int s : settings) {
    guard::ProbeConfig pc;
    pc.saliency_steps = s;
    runs.push_back(guard::smolvla::timing_to_json(guard::pi0::time_pi0_generation(policy, inputs, pc, o.reps, o.seed + 2), s));
  }
  const auto real = guard::pi0::pi0_flops(guard::pi0::Pi0Config::pi0_base(3));
  nlohmann::json out = {{"policy", o.policy},
                        {"parameters", policy.parameter_count()},
                        {"vision_layers", cfg.vision.n_layers},
                        {"gemma_layers", cfg.text.n_layers},
                        {"cameras", cfg.n_cameras},
                        {"prefix_positions", cfg.prefix_positions()},
                        {"memory_estimate_mib", need >> 20},
                        {"plain_ms", runs[0]["plain_ms"]},
                        {"guard_ms", runs[0]["guard_ms"]},
                        {"ratio", runs[0]["ratio"]},
                        {"flop_ratio", runs[0]["flop_ratio"]},
                        {"saliency_steps", runs[0]["saliency_steps"]},
                        {"runs", runs},
                        {"real_pi0_flops", guard::smolvla::flops_to_json(real)},
                        {"threads", at::get_num_threads()},
                        {"blas", guard::active_blas()},
                        {"reps", o.reps}};
  if (o.json) {
    std::printf("%s\n", out.dump(2).c_str());
    return;
  }
  std::printf("GUARD overhead, full action generation of %s (%lld parameters, %lld SigLIP / %lld Gemma layers, "
              "%lld cameras, prefix %lld; %s BLAS, %d thread(s))\n",
              o.policy.c_str(), static_cast<long long>(policy.parameter_count()), (long long)cfg.vision.n_layers,
              (long long)cfg.text.n_layers, (long long)cfg.n_cameras, (long long)cfg.prefix_positions(),
              out["blas"].get<std::string>().c_str(), at::get_num_threads());
  for (const auto& r : runs)
    std::printf("  saliency steps %-5s prefix %9.1f ms  plain %9.1f ms  GUARD %9.1f ms  wall ratio %.3fx  FLOP ratio %.3fx"
                "  (%.4f TF plain)\n",
                r["saliency_steps"].dump().c_str(), r["prefix_ms"].get<double>(), r["plain_ms"].get<double>(),
                r["guard_ms"].get<double>(), r["ratio"].get<double>(), r["flop_ratio"].get<double>(),
                r["flops"]["generation_tflops"].get<double>());
}

guard::KVCache smolvla_shaped_cache(const guard::smolvla::ExpertConfig& cfg, int n_cameras, int n_language,
                                    std::uint64_t seed) {
  auto gen = at::detail::createCPUGenerator(seed);
  guard::KVCache cache;
  for (int i = 0; i < 64 * n_cameras; ++i) cache.kinds.push_back(guard::TokenKind::kVisual);
  for (int i = 0; i < n_language; ++i) cache.kinds.push_back(guard::TokenKind::kLanguage);
  cache.kinds.push_back(guard::TokenKind::kOther);  // state token
  const auto N = cache.n_positions();
  for (std::int64_t l = 0; l < cfg.n_layers; ++l) {
    cache.keys.push_back(torch::randn({1, cfg.n_kv_heads, N, cfg.head_dim}, gen));
    cache.values.push_back(torch::randn({1, cfg.n_kv_heads, N, cfg.head_dim}, gen));
  }
  return cache;
}

void run(const Options& o) {
  if (o.policy == "pi0-shaped" || o.policy == "pi0-small") return run_pi0(o);
  if (o.policy != "expert") return run_policy(o);
  if (o.threads > 0) at::set_num_threads(o.threads);
  torch::NoGradGuard outer_no_grad;  // the probe enables autograd where it needs it
  guard::smolvla::ExpertConfig cfg;  // SmolVLA's expert: 16 layers, width 720, chunk 50
  guard::smolvla::ActionExpert expert(cfg, o.seed);
  const auto cache = smolvla_shaped_cache(cfg, o.n_cameras, o.n_language, o.seed + 1);
  const auto noise = guard::gaussian_noise({1, cfg.chunk_size, cfg.max_action_dim}, o.seed + 2);

  const double plain_ms = guard::median_ms(o.reps, [&] { guard::sample_flow(expert, cache, noise, o.steps, 0); });
  // The floor's second part: one batch-4 velocity call with the attention tap.
  const auto batch4 = cache.repeat_batch(4);
  const auto x4 = noise.expand({4, -1, -1}).contiguous();
  const double probe_step_ms = guard::median_ms(o.reps, [&] {
    guard::AttentionTap tap;
    expert.velocity(x4, torch::full({4}, 0.05), batch4, &tap);
  });

  nlohmann::json runs = nlohmann::json::array();
  guard::Selection full_selection;  // top-rho selection of the faithful pass, for agreement
  for (int s : {0, 1}) {
    guard::ProbeConfig pc;
    pc.n_flow_steps = o.steps;
    pc.saliency_steps = s;
    guard::GuardProbe probe(pc);
    probe.reset(o.seed);
    const double guard_ms = guard::median_ms(o.reps, [&] { probe.step(expert, cache, noise); });
    guard::SaliencyPass pass;
    const double saliency_ms = guard::median_ms(o.reps, [&] {
      pass = guard::saliency_pass(expert, cache, noise, o.steps, pc.grad_steps(), nullptr);
    });
    const double observe_ms = guard::median_ms(o.reps, [&] { probe.observe(expert, cache, pass); });
    // How far the cheaper pass changes what GUARD ablates: overlap of the top
    // selections with the faithful (all-steps) pass.
    const auto sel = guard::select_salient(pass.saliency, cache, pc, nullptr);
    if (s == 0) full_selection = sel;
    auto overlap = [](const std::vector<std::int64_t>& a, const std::vector<std::int64_t>& b) {
      std::int64_t n = 0;
      for (auto i : a) n += std::count(b.begin(), b.end(), i);
      return a.empty() ? 1.0 : double(n) / double(a.size());
    };
    runs.push_back({{"saliency_steps", s == 0 ? nlohmann::json("all") : nlohmann::json(s)},
                    {"grad_steps", pc.grad_steps()},
                    {"guard_ms", guard_ms},
                    {"ratio", guard_ms / plain_ms},
                    {"saliency_pass_ms", saliency_ms},
                    {"probe_ms", observe_ms},
                    {"floor_ratio", (saliency_ms + probe_step_ms) / plain_ms},
                    {"visual_selection_overlap_with_all", overlap(full_selection.visual, sel.visual)},
                    {"language_selection_overlap_with_all", overlap(full_selection.language, sel.language)}});
  }
  nlohmann::json out = {
      {"head", "smolvla-expert-shaped (16 layers self/cross, width 720, chunk 50, 5x64 KV heads)"},
      {"cache_positions", cache.n_positions()},
      {"flow_steps", o.steps},
      {"plain_ms", plain_ms},
      {"guard_ms", runs[0]["guard_ms"]},
      {"ratio", runs[0]["ratio"]},
      {"saliency_steps", "all"},
      {"batch4_step_ms", probe_step_ms},
      {"runs", runs},
      {"threads", at::get_num_threads()},
      {"blas", guard::active_blas()},
      {"reps", o.reps},
  };
  if (o.json) {
    std::printf("%s\n", out.dump(2).c_str());
    return;
  }
  std::printf("GUARD overhead, expert only (%s BLAS, %d thread(s), K = %d, cache %lld positions)\n",
              out["blas"].get<std::string>().c_str(), at::get_num_threads(), o.steps,
              static_cast<long long>(cache.n_positions()));
  std::printf("  plain sampling            %9.1f ms\n", plain_ms);
  std::printf("  batch-4 probe step        %9.1f ms\n", probe_step_ms);
  for (const auto& r : runs) {
    std::printf("  GUARD, saliency steps %-5s %9.1f ms  ratio %.2fx  (saliency pass %.1f ms, probe %.1f ms, floor %.2fx; "
                "top-set overlap with all steps: visual %.2f, language %.2f)\n",
                r["saliency_steps"].dump().c_str(), r["guard_ms"].get<double>(), r["ratio"].get<double>(),
                r["saliency_pass_ms"].get<double>(), r["probe_ms"].get<double>(), r["floor_ratio"].get<double>(),
                r["visual_selection_overlap_with_all"].get<double>(), r["language_selection_overlap_with_all"].get<double>());
  }
}

void setup(CLI::App& root) {
  auto opts = std::make_shared<Options>();
  auto* cmd = guard_cli::bench_group(root).add_subcommand(
      "overhead", "Time plain action generation vs generation with GUARD, side by side");
  cmd->add_option("--reps", opts->reps, "Timed repetitions per measurement (median reported)")->check(guard_cli::Positive);
  cmd->add_option("--threads", opts->threads, "libtorch intra-op threads (0: library default)")->check(guard_cli::NonNegative);
  cmd->add_option("--steps", opts->steps, "Flow-matching Euler steps K")->check(guard_cli::Positive);
  cmd->add_option("--cameras", opts->n_cameras, "Cameras (64 visual tokens each)")->check(guard_cli::Positive);
  cmd->add_option("--language-tokens", opts->n_language, "Language tokens in the cache")->check(guard_cli::Positive);
  cmd->add_option("--seed", opts->seed, "Seed of the random weights, cache and noise");
  cmd->add_flag("--json", opts->json, "Print JSON instead of a table");
  cmd->add_option("--policy", opts->policy,
                  "expert: the SmolVLA-shaped expert alone; smolvla-shaped: full generation at the real SmolVLA "
                  "dimensions (random weights); small: the small benchmark policy's dimensions; pi0-shaped: full "
                  "Pi0 generation at the real dimensions (3.2 B parameters, ~13 GB float32; random weights); "
                  "pi0-small: Pi0's test dimensions")
      ->check(CLI::IsMember({"expert", "smolvla-shaped", "small", "pi0-shaped", "pi0-small"}));
  cmd->add_option("--pi0-vision-layers", opts->pi0_vision_layers, "pi0-shaped: SigLIP layers (0: the real 27)")
      ->check(guard_cli::NonNegative);
  cmd->add_option("--pi0-saliency", opts->pi0_saliency, "pi0-*: saliency through all steps, the last step, or both")
      ->check(CLI::IsMember({"all", "1", "both"}))->capture_default_str();
  cmd->add_option("--pi0-gemma-layers", opts->pi0_gemma_layers, "pi0-shaped: prefix and expert layers (0: the real 18)")
      ->check(guard_cli::NonNegative);
  cmd->add_flag("--async", opts->async,
                "The closed loop instead: plain vs GUARD synchronous vs asynchronous (probe on a worker while the "
                "chunk executes), on the same episodes, at simulator speed and paced at --control-hz");
  cmd->add_option("--loop-policy", opts->loop_policy, "--async: policy folder")->capture_default_str();
  cmd->add_option("--loop-tasks", opts->loop_tasks, "--async: tasks")->capture_default_str();
  cmd->add_option("--loop-episodes", opts->loop_episodes, "--async: episodes per task")->check(guard_cli::Positive)->capture_default_str();
  cmd->add_option("--control-hz", opts->control_hz, "--async: a robot's action rate for the paced runs (0: unpaced only)")
      ->check(guard_cli::NonNegative)->capture_default_str();
  cmd->add_option("--detector", opts->detector, "--async: a fit-detector folder (default: an untrained detector of the usual size)");
  cmd->callback([opts, cmd] {
    opts->cameras_given = cmd->get_option("--cameras")->count() > 0;
    opts->async ? run_loop(*opts) : run(*opts);
  });
}

GUARD_REGISTER_COMMAND(setup);

}  // namespace
