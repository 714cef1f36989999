// guard rollout / guard merge / guard bench rollout: the monitored closed loop.
#include <ATen/Parallel.h>
#include <torch/torch.h>

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <filesystem>
#include <map>
#include <memory>
#include <nlohmann/json.hpp>
#include <sstream>
#include <string>
#include <utility>
#include <unistd.h>

#include "command.h"
#include "guard/detect/detector_bundle.h"
#include "guard/policies/smolvla/policy.h"
#include "guard/policies/smolvla/tokenizer.h"
#include "guard/rollout/loop_policy_loader.h"
#include "guard/rollout/policy_eval.h"
#include "guard/rollout/runner.h"
#include "guard/rollout/smolvla_loop_policy.h"
#include "guard/sim/tasks.h"

namespace {

// "i/n" with integers 0 <= i < n; anything else is a one-line error naming the flag.
std::pair<int, int> parse_shard(const std::string& s) {
  auto fail = [&] { throw std::invalid_argument("--shard '" + s + "': expected i/n with integers 0 <= i < n, e.g. 0/4"); };
  const auto slash = s.find('/');
  if (slash == std::string::npos) fail();
  auto parse = [&](const std::string& part) {
    if (part.empty() || part.size() > 9 || part.find_first_not_of("0123456789") != std::string::npos) fail();
    return std::stoi(part);
  };
  const int i = parse(s.substr(0, slash)), n = parse(s.substr(slash + 1));
  if (n < 1 || i >= n) fail();
  return {i, n};
}

struct Options {
  std::string policy_dir;
  std::string random_policy;  // "tiny": random weights, for smoke runs
  std::string suite = "tabletop";
  bool paired_scenes = false;  // eval-policy only
  std::string tasks = "all";
  int episodes = 50;
  std::uint64_t seed = 0;
  std::string out = "rollouts.h5";
  bool resume = false;
  std::string shard = "0/1";
  int samples = guard::rollout::RolloutConfig{}.n_samples;
  bool frames = false;
  bool nominal = false;
  bool harder = false;
  std::string variation;  // JSON object of VariationConfig fields overriding the chosen setting
  int calib_start = guard::rollout::kTabletopCalibStart, calib_end = guard::rollout::kTabletopCalibEnd;
  int n_action_steps = 0;
  std::string gripper = "continuous";  // how the chunk's grip value is executed (loop_policy.h)
  double horizon_scale = 1.0;  // eval-policy only
  int saliency_steps = 0;
  int threads = 1;
  int jobs = 1;
  std::string variants = "all";
  bool json = false;
  std::string detector;  // guard fit-detector folder: online alarms (rollout only)
  bool stop_on_alarm = false;
};

std::unique_ptr<guard::rollout::LoopPolicy> make_policy(const Options& o) {
  const auto gripper = guard::rollout::parse_gripper_mode(o.gripper);
  if (!o.policy_dir.empty()) return guard::rollout::load_loop_policy(o.policy_dir, o.n_action_steps, gripper);  // smolvla | pi0
  if (o.random_policy != "tiny") throw std::invalid_argument("give --policy DIR (or --random-policy tiny for a smoke run)");
  auto spec = guard::rollout::tiny_tabletop_spec();
  return std::make_unique<guard::rollout::SmolVlaLoopPolicy>(std::make_unique<guard::smolvla::SmolVLA>(spec.config, o.seed),
                                                             std::move(spec.tokenizer), o.n_action_steps, gripper);
}

// The chosen reset setting before --variation: its name in outputs and its fields.
std::pair<std::string, guard::sim::VariationConfig> base_setting(const Options& o) {
  if (o.nominal) return {"nominal", guard::sim::VariationConfig::nominal()};
  if (o.harder) return {"harder", guard::sim::VariationConfig::harder()};
  return {"evaluation", guard::sim::VariationConfig::evaluation()};
}

// The reset distribution: the chosen setting with --variation's fields on top.
guard::sim::VariationConfig variation_of(const Options& o) {
  const auto base = base_setting(o).second;
  if (o.variation.empty()) return base;
  const auto patch = nlohmann::json::parse(o.variation, nullptr, false);
  if (!patch.is_object())
    throw std::invalid_argument("--variation: expected a JSON object of variation fields (e.g. {\"n_distractors\": 1}), got '" +
                                o.variation + "'");
  auto merged = nlohmann::json::parse(base.to_json());
  merged.update(patch);
  auto v = guard::sim::VariationConfig::from_json(merged.dump());
  v.validate();
  return v;
}

// How the reset distribution is named in outputs: the setting's name, plus the overrides.
std::string variation_label(const Options& o) {
  const std::string base = base_setting(o).first;
  return o.variation.empty() ? base : base + " + " + o.variation;
}

guard::rollout::RolloutConfig make_config(const Options& o) {
  guard::sim::suite_tasks(o.suite);  // throws naming the known suites
  guard::rollout::RolloutConfig c;
  c.tasks = guard::sim::resolve_task_list(o.tasks, o.suite);
  if (guard::sim::suite_of(c.tasks) != o.suite)
    throw std::invalid_argument("--tasks: the tasks belong to the " + guard::sim::suite_of(c.tasks) + " suite, --suite is " + o.suite);
  c.episodes_per_task = o.episodes;
  c.seed = o.seed;
  c.variation = variation_of(o);
  c.horizon_scale = o.horizon_scale;
  c.paired_scenes = o.paired_scenes;
  c.n_samples = o.samples;
  c.record_frames = o.frames;
  c.probe.calib_start = o.calib_start;
  c.probe.calib_end = o.calib_end;
  c.probe.saliency_steps = o.saliency_steps;
  if (o.variants != "all") {
    std::vector<guard::rollout::ProbeVariant> keep;
    std::stringstream ss(o.variants);
    std::string name;
    while (std::getline(ss, name, ',')) {
      bool found = false;
      for (const auto& v : guard::rollout::default_variants())
        if (v.name == name) keep.push_back(v), found = true;
      if (!found) throw std::invalid_argument("--variants: unknown variant '" + name + "', expected 'all' or names among kv_top_10,kv_top_30,kv_top_50,kv_random_10,kv_least_10,emb_top_10");
    }
    if (keep.empty() || keep.front().name != "kv_top_10")
      throw std::invalid_argument("--variants " + o.variants + ": must start with kv_top_10 (GUARD's default)");
    c.variants = keep;
  }
  const auto [index, count] = parse_shard(o.shard);
  c.shard_index = index;
  c.shard_count = count;
  c.validate();
  return c;
}

void print_summary(const guard::rollout::CollectionSummary& s) {
  std::fprintf(stderr, "guard rollout: %d new episodes (%d resumed, %d incomplete dropped), %d successes, %.1f s\n",
               s.episodes, s.resumed, s.dropped_incomplete, s.successes, s.wall_s);
  if (s.chunk_steps > 0) {
    std::fprintf(stderr, "guard rollout: per chunk step:");
    for (int c = 0; c < guard::rollout::kNumTimings; ++c)
      std::fprintf(stderr, " %s %.1f ms", guard::rollout::kTimingNames[c], s.stage_ms[c] / s.chunk_steps);
    std::fprintf(stderr, "\n");
  }
}

void run_rollout(const Options& o) {
  at::set_num_threads(o.threads);
  std::shared_ptr<const guard::DetectorBundle> detector;
  if (!o.detector.empty()) detector = std::make_shared<const guard::DetectorBundle>(guard::load_detector_bundle(o.detector));
  auto policy = make_policy(o);
  auto cfg = make_config(o);
  cfg.detector = detector;
  cfg.stop_on_alarm = o.stop_on_alarm;
  cfg.validate();
  std::fprintf(stderr, "guard rollout: %zu tasks x %d episodes = %d episodes (shard %s), %zu probe variants, %d extra samples -> %s\n",
               cfg.tasks.size(), cfg.episodes_per_task, cfg.total_episodes(), o.shard.c_str(), cfg.variants.size(),
               cfg.n_samples, o.out.c_str());
  // alarms per task of the episodes this run collects
  struct TaskAlarms {
    int episodes = 0, alarmed = 0, stopped = 0, failures = 0, alarmed_failures = 0;
  };
  std::map<std::string, TaskAlarms> alarms;
  auto sum = guard::rollout::collect_rollouts(*policy, cfg, o.out, o.resume, [&](const guard::rollout::Progress& p) {
    if (p.last && detector) {
      auto& a = alarms[p.last->task_name];
      const bool alarmed = std::any_of(p.last->monitor_alarm.begin(), p.last->monitor_alarm.end(), [](auto x) { return x != 0; });
      ++a.episodes;
      a.alarmed += alarmed;
      a.stopped += p.last->stopped_on_alarm;
      a.failures += !p.last->success;
      a.alarmed_failures += alarmed && !p.last->success;
    }
    std::fprintf(stderr, "\r%s   ", guard::rollout::progress_line(p).c_str());
    std::fflush(stderr);
  }, o.jobs);
  std::fprintf(stderr, "\n");
  print_summary(sum);
  if (detector) {
    std::printf("| task | episodes | alarmed | failures | alarmed failures |%s\n|---|---|---|---|---|%s\n",
                o.stop_on_alarm ? " stopped |" : "", o.stop_on_alarm ? "---|" : "");
    for (const auto& [task, a] : alarms) {
      std::printf("| %s | %d | %d | %d | %d |", task.c_str(), a.episodes, a.alarmed, a.failures, a.alarmed_failures);
      if (o.stop_on_alarm) std::printf(" %d |", a.stopped);
      std::printf("\n");
    }
  }
}

// One episode of each task (--tasks) through the real collection (threads,
// HDF5 writes): per-stage time per chunk step and the wall time, projected to
// 10 tasks x 50 episodes from this run's mean episode time.
void run_bench(const Options& o) {
  at::set_num_threads(o.threads);
  auto policy = make_policy(o);
  auto cfg = make_config(o);
  cfg.episodes_per_task = 1;
  const auto dir = std::filesystem::temp_directory_path() / ("guard_bench_rollout_" + std::to_string(::getpid()));
  std::filesystem::create_directories(dir);
  const auto path = (dir / "bench.h5").string();
  guard::rollout::CollectionSummary sum;
  try {
    sum = guard::rollout::collect_rollouts(*policy, cfg, path, false, {}, o.jobs);
  } catch (...) {
    std::filesystem::remove_all(dir);
    throw;
  }
  std::filesystem::remove_all(dir);
  nlohmann::json stages = nlohmann::json::object();
  double per_chunk = 0;
  for (int c = 0; c < guard::rollout::kNumTimings; ++c) {
    stages[guard::rollout::kTimingNames[c]] = sum.stage_ms[c] / std::max(1, sum.chunk_steps);
    per_chunk += sum.stage_ms[c] / std::max(1, sum.chunk_steps);
  }
  const double projected_s = 500.0 * sum.wall_s / std::max(1, sum.episodes);
  nlohmann::json out = {{"policy", o.policy_dir.empty() ? "random-" + o.random_policy : o.policy_dir},
                        {"episodes", sum.episodes},
                        {"successes", sum.successes},
                        {"chunk_steps", sum.chunk_steps},
                        {"per_chunk_ms", stages},
                        {"per_chunk_total_ms", per_chunk},
                        {"per_control_step_ms", per_chunk / policy->n_action_steps()},
                        {"wall_s", sum.wall_s},
                        {"jobs", o.jobs},
                        {"projected_500_episodes_s", projected_s},
                        {"goal_s", 900},
                        {"threads", at::get_num_threads()},
                        {"variants", cfg.variants.size()},
                        {"samples", cfg.n_samples}};
  if (o.json) {
    std::printf("%s\n", out.dump(2).c_str());
  } else {
    std::printf("per chunk step (one job's view): ");
    for (auto it = stages.begin(); it != stages.end(); ++it) std::printf("%s %.1f ms  ", it.key().c_str(), it.value().get<double>());
    std::printf("\n%d episodes, %d chunk steps in %.1f s with %d job(s)\n", sum.episodes, sum.chunk_steps, sum.wall_s, o.jobs);
    std::printf("projected 10 tasks x 50 episodes: %.0f s (goal <= 900 s)\n", projected_s);
  }
}

struct OpenLoopOptions {
  std::string demos;   // set: the open-loop check on these demos instead of the closed loop
  int stride = 5;
  int max_demos = 10;  // per task (0: all)
};

void run_open_loop(const Options& o, const OpenLoopOptions& ol) {
  at::set_num_threads(o.threads);
  auto policy = make_policy(o);
  const auto res = guard::rollout::open_loop_error(*policy, ol.demos, ol.stride, o.seed, ol.max_demos);
  if (o.json) {
    std::printf("%s\n", res.to_json().c_str());
  } else {
    std::printf("open loop on %s (every %d-th frame, <= %d demos per task, actions in [-1, 1]):\n%s", ol.demos.c_str(),
                ol.stride, ol.max_demos, res.to_markdown().c_str());
  }
}

void run_eval_policy(const Options& o, const std::string& out_dir) {
  if (!out_dir.empty()) guard_cli::require_output_dir(out_dir, "--out");  // before any episode
  at::set_num_threads(o.threads);
  auto policy = make_policy(o);
  auto cfg = make_config(o);
  std::fprintf(stderr, "guard eval-policy: %zu tasks x %d episodes = %d episodes (shard %s), %s resets\n", cfg.tasks.size(),
               cfg.episodes_per_task, cfg.total_episodes(), o.shard.c_str(), variation_label(o).c_str());
  const auto res = guard::rollout::evaluate_policy(*policy, cfg, [&](int done, int total, int succ) {
    std::fprintf(stderr, "\reval-policy: %d/%d episodes, success %.0f %%   ", done, total, 100.0 * succ / done);
    std::fflush(stderr);
  }, o.jobs);
  std::fprintf(stderr, "\n");
  auto j = nlohmann::json::parse(res.to_json());
  j["policy"] = o.policy_dir.empty() ? "random-" + o.random_policy : o.policy_dir;
  j["seed"] = o.seed;
  j["variation"] = variation_label(o);
  j["n_action_steps"] = policy->n_action_steps();
  j["gripper"] = guard::rollout::gripper_mode_name(policy->gripper_mode());
  j["horizon_scale"] = o.horizon_scale;
  j["paired_scenes"] = o.paired_scenes;
  const auto grounding = res.grounding_json(o.paired_scenes ? cfg.episodes_per_task : 0);
  if (!grounding.is_null()) j["grounding"] = grounding;
  j["shard"] = o.shard;
  j["policy_identity"] = policy->identity();
  j["threads"] = at::get_num_threads();  // libtorch threads change floating-point sums, hence episodes
  if (o.json) {
    std::printf("%s\n", j.dump(2).c_str());
  } else {
    std::printf("%s", res.to_markdown().c_str());
    if (!grounding.is_null()) std::printf("grounding: %s\n", grounding.dump().c_str());
    std::printf("%d episodes in %.0f s (%s resets, seed %llu)\n", res.episodes, res.wall_s,
                variation_label(o).c_str(), static_cast<unsigned long long>(o.seed));
  }
  if (!out_dir.empty()) {
    std::filesystem::create_directories(out_dir);
    const auto jp = std::filesystem::path(out_dir) / "success.json";
    const auto mp = std::filesystem::path(out_dir) / "success.md";
    const auto ep = std::filesystem::path(out_dir) / "episodes.jsonl";
    guard_cli::write_text(jp, j.dump(2) + "\n");
    guard_cli::write_text(mp, res.to_markdown());
    guard_cli::write_text(ep, res.episodes_jsonl());
    std::fprintf(stderr, "eval-policy: wrote %s, %s and %s\n", jp.c_str(), mp.c_str(), ep.c_str());
  }
}

void add_common(CLI::App* cmd, const std::shared_ptr<Options>& o) {
  cmd->add_option("--policy", o->policy_dir, "Policy checkpoint folder (LeRobot layout: smolvla with tokenizer.json, or pi0 with tokenizer.model)");
  cmd->add_option("--random-policy", o->random_policy, "tiny: a random-weight tiny SmolVLA (smoke runs)")->check(CLI::IsMember({"tiny"}));
  cmd->add_option("--suite", o->suite, "Benchmark suite: tabletop or tabletop-goal");
  cmd->add_option("--tasks", o->tasks, "'all' (the suite's tasks), for tabletop-goal also 'train' or 'held_out', or comma-separated task ids");
  cmd->add_option("--seed", o->seed, "Seed of resets, sampling and probe noise")->check(guard_cli::NonNegative);
  auto* nominal = cmd->add_flag("--nominal", o->nominal, "Demonstration-like resets instead of the evaluation setting");
  cmd->add_flag("--harder", o->harder,
                "The wide setting (1.5x ranges, 2 distractors, colour and light jitter) instead of the evaluation setting")
      ->excludes(nominal);
  cmd->add_option("--variation", o->variation,
                  "JSON object of reset-variation fields overriding the evaluation / --nominal / --harder setting, e.g. "
                  "'{\"n_distractors\": 1, \"position_range_scale\": 1.25}' (fields: docs/sim.md)");
  cmd->add_option("--n-action-steps", o->n_action_steps, "Actions executed per chunk (0: the policy's)")
      ->check(guard_cli::NonNegative);
  guard_cli::add_gripper_option(cmd, &o->gripper, "default continuous");
  cmd->add_option("--threads", o->threads, "libtorch threads per job")->check(guard_cli::Positive);
  cmd->add_option("--jobs", o->jobs, "Episodes run in parallel (threads sharing the policy)")->check(guard_cli::Positive);
}

// The monitoring flags (rollout and bench rollout; eval-policy runs no probe).
void add_monitoring(CLI::App* cmd, const std::shared_ptr<Options>& o) {
  cmd->add_option("--samples", o->samples, "Extra chunks per step for FIPER/STAC")->check(guard_cli::NonNegative);
  cmd->add_option("--calib-start", o->calib_start, "GUARD calibration window start (chunk step)");
  cmd->add_option("--calib-end", o->calib_end, "GUARD calibration window end (chunk step, inclusive)");
  cmd->add_option("--saliency-steps", o->saliency_steps, "Flow steps back-propagated for saliency (0: all)");
  cmd->add_option("--variants", o->variants, "'all' or comma-separated probe variants, kv_top_10 first");
}

void setup(CLI::App& root) {
  auto o = std::make_shared<Options>();
  auto* cmd = root.add_subcommand("rollout", "Run the policy closed loop with GUARD and record monitored rollouts");
  add_common(cmd, o);
  add_monitoring(cmd, o);
  cmd->add_option("--episodes", o->episodes, "Episodes per task")->check(guard_cli::Positive);
  cmd->add_option("--out", o->out, "Output HDF5 file");
  cmd->add_flag("--resume", o->resume, "Continue an interrupted file");
  cmd->add_option("--shard", o->shard, "i/n: run the episodes with index % n == i");
  cmd->add_flag("--frames", o->frames, "Store both camera frames of every chunk step");
  auto* detector = cmd->add_option("--detector", o->detector,
                  "Detector folder (guard fit-detector --out): online alarms, q_t / tau_t / alarm recorded per chunk step")
      ->check(CLI::ExistingDirectory);
  cmd->add_flag("--stop-on-alarm", o->stop_on_alarm, "End an episode at its first alarm (needs --detector; recorded)")
      ->needs(detector);
  cmd->callback([o] { run_rollout(*o); });

  auto eo = std::make_shared<Options>();
  auto eval_out = std::make_shared<std::string>();
  auto* ev = root.add_subcommand("eval-policy", "Closed-loop success per task, without monitoring (same episodes as guard rollout)");
  add_common(ev, eo);
  ev->add_option("--episodes", eo->episodes, "Episodes per task")->check(guard_cli::Positive);
  ev->add_option("--shard", eo->shard, "i/n: run the episodes with index % n == i");
  ev->add_option("--out", *eval_out, "Folder for success.json, success.md and episodes.jsonl (each episode's outcome and final world state)");
  ev->add_flag("--json", eo->json, "Print JSON instead of the table");
  ev->add_option("--horizon-scale", eo->horizon_scale,
                 "Episode step limit as a multiple of each task's own (1: the benchmark's); does the policy succeed "
                 "given more time?")
      ->check(CLI::Range(0.05, 20.0));
  ev->add_flag("--paired-scenes", eo->paired_scenes,
               "Episode k of every task on the same reset seed (tabletop-goal: one scene per family, only the "
               "instruction differs), and the swapped-colour grounding check in success.json");
  auto ol = std::make_shared<OpenLoopOptions>();
  ev->add_option("--demos", ol->demos,
                 "Open-loop check instead: the policy's chunks against the expert's actions on these demonstrations")
      ->check(CLI::ExistingFile);
  ev->add_option("--stride", ol->stride, "Open loop: every n-th frame of a demo")->check(guard_cli::Positive);
  ev->add_option("--max-demos", ol->max_demos, "Open loop: demos per task (0: all)")->check(guard_cli::NonNegative);
  ev->callback([eo, eval_out, ol] {
    if (!ol->demos.empty()) run_open_loop(*eo, *ol);
    else run_eval_policy(*eo, *eval_out);
  });

  auto shards = std::make_shared<std::vector<std::string>>();
  auto out = std::make_shared<std::string>("rollouts.h5");
  auto* merge = root.add_subcommand("merge", "Join rollout shards into one file");
  merge->add_option("shards", *shards, "Shard files")->required()->check(CLI::ExistingFile);
  merge->add_option("--out", *out, "Merged file")->required();
  merge->callback([shards, out] {
    const int n = guard::rollout::merge_rollouts(*shards, *out);
    std::fprintf(stderr, "guard merge: %d episodes into %s\n", n, out->c_str());
  });

  auto bo = std::make_shared<Options>();
  auto* bench = guard_cli::bench_group(root).add_subcommand("rollout", "Time per control step split into simulator, policy, probe and baselines");
  add_common(bench, bo);
  add_monitoring(bench, bo);
  bench->add_flag("--json", bo->json, "Print JSON");
  bench->callback([bo] { run_bench(*bo); });
}

GUARD_REGISTER_COMMAND(setup);

}  // namespace
