// guard demo [--out DIR] [--full] [--suite S]: the main job. With the suite's shipped
// policy (assets/policy/), collect monitored rollouts on the evaluation
// resets, measure GUARD's overhead on that policy, run the task-held-out
// comparison of GUARD and the nine baselines, draw the figures and the
// saliency overlay, and print Table 1 and the online-detection summary.
// The default suite is tabletop-goal (50 tasks where the instruction decides the cube
// and the goal; smolvla_goal_small); --suite tabletop is the first suite (10 tasks;
// smolvla_tabletop_small). Reduced (default): 8 episodes per tabletop-goal task (20 per
// tabletop task), 3 configurations per method; --full: 20 (50), 6 configurations. Both run 10
// task-held-out splits on the task horizon (protocol.h), 4 actions per chunk,
// and cap the training epochs (EvalConfig::use_quick_budget).
// Re-running with the same --out resumes the rollout collection.
#include <ATen/Parallel.h>
#include <torch/torch.h>

#include <chrono>
#include <cstdio>
#include <filesystem>
#include <memory>
#include <nlohmann/json.hpp>
#include <string>

#include "command.h"
#include "protocol_flags.h"
#include "guard/core/timing.h"
#include "guard/eval/figures.h"
#include "guard/eval/protocol.h"
#include "guard/eval/report.h"
#include "guard/eval/rollout_dataset.h"
#include "guard/eval/saliency_overlay.h"
#include "guard/io/hdf5.h"
#include "guard/io/record_store.h"
#include "guard/policies/pi0/flops.h"
#include "guard/policies/pi0/overhead.h"
#include "guard/policies/smolvla/overhead.h"
#include "guard/rollout/loop_policy_loader.h"
#include "guard/rollout/pi0_loop_policy.h"
#include "guard/rollout/runner.h"
#include "guard/rollout/smolvla_loop_policy.h"
#include "guard/sim/tasks.h"

#ifndef GUARD_DEFAULT_POLICY_DIR
#define GUARD_DEFAULT_POLICY_DIR "assets/policy/smolvla_tabletop_small"
#endif
#ifndef GUARD_DEFAULT_GOAL_POLICY_DIR
#define GUARD_DEFAULT_GOAL_POLICY_DIR "assets/policy/smolvla_goal_small"
#endif

namespace {

namespace fs = std::filesystem;
using Clock = std::chrono::steady_clock;

struct Options {
  std::string out = "guard_demo";
  std::string policy;                   // "": the suite's shipped policy (default_policy)
  std::string suite = "tabletop-goal";  // benchmark suite (sim/tasks.h); all of its tasks are rolled out
  bool full = false;
  int episodes = 0;  // per task; 0: default_episodes
  int jobs = 2;
  int threads = 1;
  std::uint64_t seed = 0;
  int overhead_reps = 5;
  int calib_start = guard::rollout::kTabletopCalibStart;  // GUARD's calibration window (chunk steps)
  int calib_end = guard::rollout::kTabletopCalibEnd;
  int n_action_steps = guard::rollout::kTabletopNActionSteps;  // executed per chunk (0: the policy's)
  std::string gripper;  // how the chunk's grip value is executed (loop_policy.h); "": the suite's (default_gripper)
  guard_cli::ProtocolFlags protocol;
};

// The policy shipped for a suite: each suite's instructions and scenes are its own.
std::string default_policy(const std::string& suite) {
  return suite == "tabletop-goal" ? GUARD_DEFAULT_GOAL_POLICY_DIR : GUARD_DEFAULT_POLICY_DIR;
}

// How the suite's shipped policy is deployed: the goal policy was chosen with the binary
// gripper on its validation resets (docs/policies.md); tabletop's runs keep the continuous one.
std::string default_gripper(const std::string& suite) { return suite == "tabletop-goal" ? "binary" : "continuous"; }

// Episodes per task: tabletop-goal has 50 tasks against tabletop's 10, so fewer per task
// keep the reduced run near 400 episodes (tabletop: 200) and --full at 1000 (500).
int default_episodes(const std::string& suite, bool full) {
  if (suite == "tabletop-goal") return full ? 20 : 8;
  return full ? 50 : 20;
}

double seconds_since(Clock::time_point t) { return std::chrono::duration<double>(Clock::now() - t).count(); }

void stage(int i, const char* what) { std::fprintf(stderr, "\n== guard demo [%d/5] %s\n", i, what); }

// GUARD's overhead on the shipped policy (measured) and at the real SmolVLA
// dimensions (analytic FLOPs; its wall clock is `guard bench overhead --policy smolvla-shaped`).
nlohmann::json measure_overhead(guard::smolvla::SmolVLA& model, const Options& o) {
  torch::NoGradGuard no_grad;
  const auto& cfg = model.config();
  const auto inputs = guard::smolvla::random_prefix_inputs(cfg, cfg.tokenizer_max_length / 2, o.seed + 11);
  const nlohmann::json runs = guard::smolvla::time_saliency_settings(model, inputs, o.overhead_reps, o.seed + 12);
  const auto base = guard::smolvla::SmolVLAConfig::smolvla_base(2);
  return {{"policy", "shipped policy"},
          {"parameters", model.parameter_count()},
          {"runs", runs},
          {"reference_flops",
           {{"SmolVLA-base dims, all steps", guard::smolvla::flops_to_json(guard::smolvla::smolvla_flops(base))},
            {"SmolVLA-base dims, last step only", guard::smolvla::flops_to_json(guard::smolvla::smolvla_flops(base, 48, 1))}}},
          {"reps", o.overhead_reps},
          {"blas", guard::active_blas()},
          {"threads", at::get_num_threads()}};
}

// The same for a Pi0 folder: its own dimensions measured, the real Pi0 analytic.
nlohmann::json measure_overhead_pi0(guard::pi0::Pi0& model, const Options& o) {
  torch::NoGradGuard no_grad;
  const auto& cfg = model.config();
  const auto inputs = guard::pi0::random_pi0_inputs(cfg, cfg.tokenizer_max_length / 2, o.seed + 11);
  nlohmann::json runs = nlohmann::json::array();
  for (int s : {0, 1}) {
    guard::ProbeConfig pc;
    pc.saliency_steps = s;
    runs.push_back(guard::smolvla::timing_to_json(guard::pi0::time_pi0_generation(model, inputs, pc, o.overhead_reps, o.seed + 12), s));
  }
  const auto base = guard::pi0::Pi0Config::pi0_base(3);
  return {{"policy", "the policy"},
          {"parameters", model.parameter_count()},
          {"runs", runs},
          {"reference_flops",
           {{"Pi0-base dims, all steps", guard::smolvla::flops_to_json(guard::pi0::pi0_flops(base))},
            {"Pi0-base dims, last step only", guard::smolvla::flops_to_json(guard::pi0::pi0_flops(base, -1, 1))}}},
          {"reps", o.overhead_reps},
          {"blas", guard::active_blas()},
          {"threads", at::get_num_threads()}};
}

// One failed and one successful episode (the same task when possible), framed by replay.
// Language positions are labelled with SmolVLA's tokens; Pi0's (sentencepiece ids) show as "#i".
std::vector<guard::eval::OverlayEpisode> overlay_episodes(const std::string& rollouts, guard::rollout::LoopPolicy& policy) {
  auto f = guard::io::Hdf5File::open(rollouts, guard::io::FileMode::kReadOnly);
  const auto variation = guard::sim::VariationConfig::from_json(f.attr_string("variation"));
  auto data = f.open_group("data");
  // Choose from the attributes; read only the two chosen episodes.
  struct Brief {
    std::string group, task;
    bool success;
  };
  std::vector<Brief> all;
  for (const auto& name : guard::io::list_records(data, "ep_")) {
    auto g = data.open_group(name);
    all.push_back({name, g.attr_string("task_name"), g.attr_int64("success") != 0});
  }
  const Brief* pick[2] = {nullptr, nullptr};  // failure, success
  for (const auto& a : all) {
    if (a.success) continue;
    for (const auto& b : all)
      if (b.success && b.task == a.task) {
        pick[0] = &a;
        pick[1] = &b;
        break;
      }
    if (pick[0]) break;
  }
  for (const auto& a : all)
    if (!pick[a.success ? 1 : 0]) pick[a.success ? 1 : 0] = &a;
  std::vector<guard::eval::OverlayEpisode> out;
  auto* smolvla = dynamic_cast<guard::rollout::SmolVlaLoopPolicy*>(&policy);
  for (const auto* p : pick) {
    if (!p) continue;
    guard::eval::OverlayEpisode e;
    e.record = guard::rollout::read_episode(data.open_group(p->group));
    const auto& r = e.record;
    e.title = std::string(r.success ? "success" : "failure") + " (" + r.task_name + ", episode " +
              std::to_string(r.global_index) + "): " + r.instruction;
    e.frames = guard::rollout::replay_frames(r, variation);
    if (smolvla) {
      const auto& tok = smolvla->tokenizer();
      const auto ids = tok.encode_task(r.instruction, smolvla->model().config().tokenizer_max_length);
      for (std::size_t i = 0; i < ids.ids.size(); ++i)
        if (ids.mask[i]) e.language_tokens.push_back(ids.ids[i] == tok.token_to_id("\n") ? "\\n" : tok.id_to_token(ids.ids[i]));
    }
    out.push_back(std::move(e));
  }
  return out;
}

void run(const Options& o) {
  const auto t_start = Clock::now();
  at::set_num_threads(o.threads);
  guard_cli::require_output_dir(o.out, "--out");
  const int episodes = o.episodes > 0 ? o.episodes : default_episodes(o.suite, o.full);
  const std::string policy_dir = o.policy.empty() ? default_policy(o.suite) : o.policy;
  std::fprintf(stderr, "guard demo: %s run, policy %s, suite %s, %d episodes per task, %d job(s), output %s\n",
               o.full ? "full" : "reduced", policy_dir.c_str(), o.suite.c_str(), episodes, o.jobs, o.out.c_str());
  const std::string gripper = o.gripper.empty() ? default_gripper(o.suite) : o.gripper;
  auto policy = guard::rollout::load_loop_policy(policy_dir, o.n_action_steps, guard::rollout::parse_gripper_mode(gripper));

  // 1. monitored rollouts (resumable)
  stage(1, "monitored rollouts on the evaluation resets");
  guard::rollout::RolloutConfig rc;
  rc.tasks = guard::sim::resolve_task_list("all", o.suite);  // throws naming the known suites
  rc.episodes_per_task = episodes;
  rc.seed = o.seed;
  rc.variation = guard::sim::VariationConfig::evaluation();
  rc.probe.calib_start = o.calib_start;
  rc.probe.calib_end = o.calib_end;
  const std::string rollouts = (fs::path(o.out) / "rollouts.h5").string();
  const bool resume = fs::exists(rollouts);
  if (resume) std::fprintf(stderr, "guard demo: resuming %s\n", rollouts.c_str());
  const auto sum = guard::rollout::collect_rollouts(*policy, rc, rollouts, resume, [&](const guard::rollout::Progress& p) {
    std::fprintf(stderr, "\r%s   ", guard::rollout::progress_line(p).c_str());
    std::fflush(stderr);
  }, o.jobs);
  std::fprintf(stderr, "\nguard demo: %d new episodes in %.0f s (%d resumed), %d successes\n", sum.episodes, sum.wall_s,
               sum.resumed, sum.successes);

  // 2. overhead on this policy
  stage(2, "GUARD overhead on the shipped policy");
  auto* smolvla = dynamic_cast<guard::rollout::SmolVlaLoopPolicy*>(policy.get());
  const auto overhead = smolvla ? measure_overhead(smolvla->model(), o)
                                : measure_overhead_pi0(dynamic_cast<guard::rollout::Pi0LoopPolicy&>(*policy).model(), o);
  std::fprintf(stderr, "guard demo: wall-clock ratio %.2fx (saliency through all steps), %.2fx (last step)\n",
               overhead["runs"][0]["ratio"].get<double>(), overhead["runs"][1]["ratio"].get<double>());

  // 3. the comparison
  stage(3, "task-held-out comparison of GUARD and the baselines");
  auto data = guard::eval::read_rollout_dataset(rollouts);
  guard::eval::EvalConfig ec;
  ec.splits.seed = o.seed;
  // Training epochs are capped in both modes (SAFE 100, LogpZO 50, FIPER 30, GUARD 20): the
  // published uncapped epochs take hours on 2 cores (`guard evaluate` without --quick runs them).
  ec.use_quick_budget();
  o.protocol.apply(ec, o.full ? 3 : 1);  // the reduced run refits each variant once (time budget)
  // the same number of configurations for every method (its epoch caps: results.json, methods.*.budget)
  ec.budget = o.full ? 6 : 3;
  ec.guard_budget = ec.budget;
  const auto t_eval = Clock::now();
  ec.log = [&](const std::string& s) { std::fprintf(stderr, "  [%4.0f s] %s\n", seconds_since(t_eval), s.c_str()); };
  std::vector<guard::eval::ScoreRow> scores;
  auto results = guard::eval::run_protocol(data, ec, &scores);
  guard::eval::write_scores_jsonl((fs::path(o.out) / "scores.jsonl").string(), scores);
  results["overhead"] = overhead;
  results["demo"] = {{"mode", o.full ? "full" : "reduced"}, {"policy", policy_dir}, {"suite", o.suite}, {"episodes_per_task", episodes},
                     {"jobs", o.jobs}, {"seed", o.seed}, {"gripper", gripper}};

  // 4. report first (nothing computed is lost if a figure fails), then the figures
  stage(4, "report and figures");
  auto write_results = [&] {
    results["demo"]["wall_s"] = seconds_since(t_start);
    guard_cli::write_text(fs::path(o.out) / "results.json", results.dump(2) + "\n");
    guard_cli::write_text(fs::path(o.out) / "report.md", guard::eval::render_report(results));
  };
  write_results();
  const std::string fig_dir = (fs::path(o.out) / "figures").string();
  auto pngs = guard::eval::render_figures(results, data, fig_dir);
  pngs.push_back(guard::eval::render_saliency_overlay(overlay_episodes(rollouts, *policy), fig_dir));
  for (const auto& p : pngs) {
    std::fprintf(stderr, "guard demo: wrote %s\n", p.c_str());
    results["figures"].push_back(fs::relative(p, o.out).string());
  }
  write_results();

  // 5. summary
  stage(5, "summary");
  std::printf("%s\n%s", guard::eval::render_table1(results).c_str(), guard::eval::render_online_summary(results).c_str());
  std::printf("\nguard demo: %s/report.md, %s/results.json, figures in %s (%.1f min)\n", o.out.c_str(), o.out.c_str(),
              fig_dir.c_str(), seconds_since(t_start) / 60.0);
}

void setup(CLI::App& root) {
  auto o = std::make_shared<Options>();
  auto* cmd = root.add_subcommand("demo", "The end-to-end demo: rollouts of the shipped policy, the comparison, report and figures");
  cmd->add_option("--out", o->out, "Output folder (rollouts.h5, results.json, report.md, figures/); re-running resumes");
  cmd->add_flag("--full", o->full,
                "Paper-scale run: 20 episodes per tabletop-goal task (50 per tabletop task), 6 configurations per method "
                "(epochs capped; reduced: 8 (20) and 3)");
  cmd->add_option("--policy", o->policy, "Policy checkpoint folder (default: the suite's shipped policy, "
                                         "assets/policy/smolvla_goal_small or smolvla_tabletop_small)");
  cmd->add_option("--suite", o->suite, "Benchmark suite whose tasks are rolled out: tabletop-goal or tabletop")
      ->check(CLI::IsMember({"tabletop-goal", "tabletop"}))
      ->capture_default_str();
  cmd->add_option("--episodes", o->episodes, "Episodes per task (default 8 on tabletop-goal, 20 on tabletop; "
                                             "with --full 20 and 50)")->check(guard_cli::NonNegative);
  cmd->add_option("--jobs", o->jobs, "Episodes run in parallel")->check(guard_cli::Positive);
  cmd->add_option("--threads", o->threads, "libtorch threads per job");
  cmd->add_option("--seed", o->seed, "Seed of the resets, sampling, probes and splits");
  cmd->add_option("--calib-start", o->calib_start, "GUARD calibration window start (chunk step)")->check(guard_cli::NonNegative);
  cmd->add_option("--calib-end", o->calib_end, "GUARD calibration window end (chunk step, inclusive)")->check(guard_cli::NonNegative);
  cmd->add_option("--overhead-reps", o->overhead_reps, "Timed repetitions of the overhead measurement")->check(guard_cli::Positive);
  cmd->add_option("--n-action-steps", o->n_action_steps, "Actions executed per chunk (0: the policy's)")->check(guard_cli::NonNegative)->capture_default_str();
  guard_cli::add_gripper_option(cmd, &o->gripper,
                                "default binary on tabletop-goal (its shipped policy was chosen with it), "
                                "continuous on tabletop");
  o->protocol.add_to(cmd);
  cmd->callback([o] { run(*o); });
}

GUARD_REGISTER_COMMAND(setup);

}  // namespace
