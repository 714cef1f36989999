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
#include <cstdio>
#include <nlohmann/json.hpp>
#include <string>
#include <vector>

#include "command.h"
#include "guard/core/flow_sampler.h"
#include "guard/core/timing.h"
#include "guard/policies/smolvla/expert.h"
#include "guard/policies/smolvla/overhead.h"
#include "guard/probe/ablation.h"
#include "guard/probe/counterfactual_probe.h"
#include "guard/probe/guard_probe.h"

namespace {

struct Options {
  int reps = 3;
  int threads = 0;  // 0: keep libtorch's default
  int steps = 10;
  int n_cameras = 2;
  int n_language = 48;
  bool json = false;
  std::uint64_t seed = 0;
  std::string policy = "expert";  // expert | smolvla-shaped | small
};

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
                  "dimensions (random weights); small: the small benchmark policy's dimensions")
      ->check(CLI::IsMember({"expert", "smolvla-shaped", "small"}));
  cmd->callback([opts] { run(*opts); });
}

GUARD_REGISTER_COMMAND(setup);

}  // namespace
