// guard collect-demos: runs the scripted experts of the tabletop suite and
// appends their successful episodes to an HDF5 file (robomimic/LIBERO layout,
// see docs/sim.md), with a progress bar on stderr. A killed run loses at most
// the episode in flight; --resume continues it. With --takeover-policy a policy
// drives each episode's start and the expert's part from the handover is recorded
// (rollout/takeover.h).
#include <ATen/Parallel.h>

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <map>
#include <memory>
#include <string>

#include "command.h"
#include "guard/rollout/loop_policy_loader.h"
#include "guard/rollout/takeover.h"
#include "guard/sim/demos.h"

namespace {

struct Options {
  std::string suite = "tabletop";
  std::string tasks = "all";
  int episodes = 10;
  std::string episodes_for;  // "task=n,task=n"
  std::string out;
  bool resume = false;
  std::string video;
  int video_episodes = 1;
  int image_size = 64;
  std::uint64_t seed = 0;
  bool harder = false;
  double action_noise = -1;  // < 0: the variation's own
  double action_push = -1;   // < 0: the variation's own
  int gzip = 4;
  std::string takeover_policy;  // a policy folder: takeover demonstrations
  int takeover_min = 4, takeover_max = 120;
  int n_action_steps = 4;
  std::string gripper = "continuous";
  int threads = 0;  // libtorch threads (0: libtorch's default)
};

std::string hms(double s) {
  const int t = static_cast<int>(s + 0.5);
  char buf[32];
  if (t >= 3600) std::snprintf(buf, sizeof(buf), "%dh%02dm", t / 3600, (t / 60) % 60);
  else if (t >= 60) std::snprintf(buf, sizeof(buf), "%dm%02ds", t / 60, t % 60);
  else std::snprintf(buf, sizeof(buf), "%ds", t);
  return buf;
}

// "close_drawer=30,drawer_put_cube=300" -> {task: count}; a malformed entry is an error naming it.
std::map<std::string, int> parse_episodes_for(const std::string& text) {
  std::map<std::string, int> out;
  std::size_t start = 0;
  while (start < text.size()) {
    const std::size_t end = std::min(text.find(',', start), text.size());
    const std::string item = text.substr(start, end - start);
    const std::size_t eq = item.find('=');
    std::size_t used = 0;
    int n = 0;
    try {
      if (eq != std::string::npos) n = std::stoi(item.substr(eq + 1), &used);
    } catch (const std::exception&) {
      used = 0;
    }
    if (eq == std::string::npos || eq == 0 || used == 0 || eq + 1 + used != item.size())
      throw CLI::ValidationError("--episodes-for", "expected task=count entries separated by commas, got '" + item + "'");
    out[item.substr(0, eq)] = n;
    start = end + 1;
  }
  return out;
}

void run(const Options& o) {
  guard::sim::DemoCollectConfig cfg;
  cfg.suite = o.suite;
  cfg.tasks = guard::sim::resolve_task_list(o.tasks, o.suite);
  cfg.episodes_per_task = o.episodes;
  cfg.episodes_for = parse_episodes_for(o.episodes_for);
  cfg.out_path = o.out;
  cfg.resume = o.resume;
  cfg.seed = o.seed;
  cfg.env.image_size = o.image_size;
  if (o.harder) cfg.env.variation = guard::sim::VariationConfig::harder();
  // DART-style perturbation: the environment adds the noise to the executed
  // action, the file keeps the expert's own (clean) action, so the policy
  // learns how the expert recovers from states its own errors lead to.
  if (o.action_noise >= 0) cfg.env.variation.action_noise = o.action_noise;
  if (o.action_push >= 0) cfg.env.variation.action_push = o.action_push;
  cfg.gzip_level = o.gzip;
  cfg.video_dir = o.video;
  cfg.video_episodes = o.video_episodes;
  std::unique_ptr<guard::rollout::LoopPolicy> lead_policy;
  if (!o.takeover_policy.empty()) {
    if (o.threads > 0) at::set_num_threads(o.threads);
    lead_policy = guard::rollout::load_loop_policy(o.takeover_policy, o.n_action_steps, guard::rollout::parse_gripper_mode(o.gripper));
    const guard::rollout::TakeoverOptions to{o.takeover_min, o.takeover_max};
    cfg.lead = guard::rollout::policy_lead(*lead_policy, to);
    cfg.lead_json = guard::rollout::policy_lead_json(*lead_policy, to);
    std::fprintf(stderr, "takeover: %s drives each episode until a step in [%d, %d], then the expert; only its part is recorded\n",
                 cfg.lead_json.c_str(), o.takeover_min, o.takeover_max);
  }
  cfg.validate();

  int start_total = -1;
  auto progress = [&](const guard::sim::DemoProgress& p) {
    if (start_total < 0) start_total = p.total_demos - (p.last_success ? 1 : 0);
    const int width = 30;
    const double frac = p.total_target ? static_cast<double>(p.total_demos) / p.total_target : 1.0;
    const int filled = static_cast<int>(frac * width + 0.5);
    std::string bar(static_cast<std::size_t>(filled), '#');
    bar += std::string(static_cast<std::size_t>(width - filled), '.');
    const int done_now = p.total_demos - start_total;
    const double rate = p.elapsed_s > 0 ? done_now / p.elapsed_s : 0.0;
    const double eta = rate > 0 ? (p.total_target - p.total_demos) / rate : 0.0;
    std::fprintf(stderr, "\r[%s] %d/%d demos | %-16s %d/%d (expert %d/%d ok) | %.2f demos/s | ETA %s   ", bar.c_str(),
                 p.total_demos, p.total_target, p.task_id.c_str(), p.task_demos, p.task_target, p.task_demos,
                 p.task_attempts, rate, hms(eta).c_str());
    std::fflush(stderr);
  };
  const auto t0 = std::chrono::steady_clock::now();
  const auto result = guard::sim::collect_demos(cfg, progress);
  const double secs = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  std::fprintf(stderr, "\n");
  if (result.removed_incomplete > 0)
    std::printf("removed %d incomplete demo group(s) left by an interrupted run\n", result.removed_incomplete);
  const bool takeover = static_cast<bool>(cfg.lead);
  std::printf("%-30s %7s %9s %13s%s\n", "task", "demos", "attempts", "expert_rate", takeover ? "  lead_ended" : "");
  int demos = 0, attempts = 0, ended = 0;
  for (const auto& t : result.tasks) {
    std::printf("%-30s %7d %9d %12.1f%%", t.task_id.c_str(), t.demos, t.attempts, 100.0 * t.success_rate());
    if (takeover) std::printf("  %10d", t.lead_ended);
    std::printf("\n");
    demos += t.demos;
    attempts += t.attempts;
    ended += t.lead_ended;
  }
  std::printf("%-30s %7d %9d %12.1f%%", "all", demos, attempts, attempts ? 100.0 * demos / attempts : 0.0);
  if (takeover) std::printf("  %10d", ended);
  std::printf("\n");
  std::printf("wrote %d demos to %s in %s\n", result.written, cfg.out_path.c_str(), hms(secs).c_str());
}

void setup(CLI::App& root) {
  auto opts = std::make_shared<Options>();
  auto* cmd = root.add_subcommand("collect-demos", "Record successful scripted-expert episodes into an HDF5 file");
  cmd->add_option("--suite", opts->suite, "Task suite: tabletop or tabletop-goal");
  cmd->add_option("--tasks", opts->tasks,
                  "'all' (the suite's tasks), for tabletop-goal 'train' (its training compositions: what a policy "
                  "may be trained on) or 'held_out', or comma-separated task ids");
  cmd->add_option("--episodes", opts->episodes, "Successful episodes per task")->check(CLI::Range(1, 50000));
  cmd->add_option("--episodes-for", opts->episodes_for,
                  "Per-task counts replacing --episodes for those tasks, e.g. close_drawer=30,drawer_put_cube=300");
  cmd->add_option("--out", opts->out, "Output HDF5 file")->required();
  cmd->add_flag("--resume", opts->resume, "Continue an existing file (drops an episode cut off by a crash)");
  cmd->add_option("--video", opts->video, "Directory for PNG frames and a contact sheet of the first episode(s) of each task");
  cmd->add_option("--video-episodes", opts->video_episodes, "Episodes per task written to --video")->check(guard_cli::NonNegative);
  cmd->add_option("--image-size", opts->image_size, "Square image size: 64, 96 or 128");
  cmd->add_option("--seed", opts->seed, "Base seed (attempt k of task t uses seed + 100000 t + k)");
  cmd->add_flag("--harder", opts->harder, "Use the harder-evaluation variation instead of the nominal one");
  cmd->add_option("--action-noise", opts->action_noise,
                  "Std of Gaussian noise added to each executed action (DART-style perturbation; the demos record "
                  "the expert's clean actions). Default: the variation's (0 nominal)")
      ->check(CLI::Range(0.0, 2.0));
  cmd->add_option("--action-push", opts->action_push,
                  "Per-step probability of a detour: the next 4 executed actions move 2.4-6 cm in one random x/y "
                  "direction whatever the expert commands (the demos record the expert's actions, so they show it "
                  "re-centring from offsets). Default: the variation's (0)")
      ->check(CLI::Range(0.0, 1.0));
  cmd->add_option("--gzip", opts->gzip, "Deflate level of the image datasets (-1 = none)")->check(CLI::Range(-1, 9));
  auto* takeover = cmd->add_option("--takeover-policy", opts->takeover_policy,
                  "Takeover demonstrations (DAgger-style): this policy folder drives each episode until a handover "
                  "step drawn from the seed, then the expert takes over and only its part is recorded (a task stops "
                  "at 4x its episodes + 20 attempts)");
  cmd->add_option("--takeover-min", opts->takeover_min, "Earliest handover (control step)")->check(guard_cli::NonNegative)->capture_default_str()->needs(takeover);
  cmd->add_option("--takeover-max", opts->takeover_max, "Latest handover (control step)")->check(guard_cli::NonNegative)->capture_default_str()->needs(takeover);
  cmd->add_option("--n-action-steps", opts->n_action_steps, "With --takeover-policy: actions executed per chunk")
      ->check(guard_cli::Positive)->capture_default_str()->needs(takeover);
  guard_cli::add_gripper_option(cmd, &opts->gripper, "with --takeover-policy; default continuous")->needs(takeover);
  cmd->add_option("--threads", opts->threads, "With --takeover-policy: libtorch threads")->check(guard_cli::Positive)->needs(takeover);
  cmd->callback([opts] { run(*opts); });
}

GUARD_REGISTER_COMMAND(setup);

}  // namespace
