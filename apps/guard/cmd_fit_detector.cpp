// guard fit-detector: the protocol's GUARD search and fit on a rollout file's
// tasks, saved as a detector folder an online monitor loads (guard rollout
// --detector, guard::Monitor). See include/guard/eval/deploy.h.
#include <cstdio>
#include <memory>
#include <nlohmann/json.hpp>
#include <string>
#include <vector>

#include "command.h"
#include "guard/detect/detector_bundle.h"
#include "guard/eval/deploy.h"
#include "guard/eval/rollout_dataset.h"

namespace {

struct Options {
  std::string rollouts, out;
  double alpha = 0.1;
  std::vector<std::string> tasks;
  std::uint64_t seed = 0;
  std::size_t guard_budget = 6;
  std::string variant = "kv_top_10";
  bool quick = false;
  int threads = 1;
  int min_monitored = 3;
};

void run(const Options& o) {
  guard_cli::require_output_dir(o.out, "--out");
  guard::eval::DatasetOptions dopt;
  dopt.default_variant = o.variant;
  dopt.leave_one_out_streams = false;
  const auto data = guard::eval::read_rollout_dataset(o.rollouts, dopt);
  guard::eval::EvalConfig cfg;
  cfg.splits.seed = o.seed;
  cfg.guard_budget = o.guard_budget;
  cfg.min_monitored = o.min_monitored;
  cfg.threads = o.threads;
  if (o.quick) cfg.use_quick_budget();
  cfg.log = [](const std::string& s) { std::fprintf(stderr, "guard %s\n", s.c_str()); };
  guard::eval::DeployOptions d;
  d.tasks = o.tasks;
  d.alpha = o.alpha;
  d.source = o.rollouts;
  std::fprintf(stderr, "guard fit-detector: %zu rollouts from %s, %zu configurations\n", data.set.size(), o.rollouts.c_str(),
               o.guard_budget);
  const auto res = guard::eval::fit_deployable_detector(data, cfg, d);
  guard::save_detector_bundle(*res.bundle, o.out, res.model_card);
  const auto card = nlohmann::json::parse(res.card_json);
  const auto& h = card["scores"]["held_out"];
  auto pct = [](const nlohmann::json& x) { return x.is_number() ? 100.0 * x.get<double>() : std::nan(""); };
  std::printf("held-out: %d episodes, within-task ROC-AUC %.1f, within-task balanced accuracy %.1f at alpha %.2f\n",
              h["n"].get<int>(), pct(h["within_task_auc"]), pct(h["balanced_accuracy_within_task"]), o.alpha);
  std::fprintf(stderr, "guard fit-detector: wrote %s (guard.json, detector.json, detector.safetensors, model_card.md)\n",
               o.out.c_str());
}

void setup(CLI::App& root) {
  auto o = std::make_shared<Options>();
  auto* cmd = root.add_subcommand("fit-detector", "Fit GUARD's detector on a rollout file and save it for online monitoring");
  cmd->add_option("--rollouts", o->rollouts, "Monitored rollouts (guard rollout --out)")->required()->check(CLI::ExistingFile);
  cmd->add_option("--out", o->out, "Detector folder to write (guard.json, detector.*, model_card.md)")->required();
  cmd->add_option("--alpha", o->alpha, "Miscoverage level of the alarm band, in (0, 1)")
      ->check(guard_cli::OpenUnitInterval)->capture_default_str();
  cmd->add_option("--tasks", o->tasks, "Fit on these tasks only (default: every task in the file)")->delimiter(',');
  cmd->add_option("--seed", o->seed, "Seed of the split and the search")->check(guard_cli::NonNegative)->capture_default_str();
  cmd->add_option("--guard-budget", o->guard_budget, "GUARD configurations tried")->check(guard_cli::Positive)->capture_default_str();
  cmd->add_option("--variant", o->variant, "Probe variant whose stream the detector reads (a KV-cache variant)")->capture_default_str();
  cmd->add_option("--threads", o->threads, "libtorch threads of the fits")->check(guard_cli::Positive)->capture_default_str();
  cmd->add_option("--min-monitored", o->min_monitored, "Tasks monitored for fewer chunk steps after the calibration window are left out")
      ->check(guard_cli::Positive)->capture_default_str();
  cmd->add_flag("--quick", o->quick, "Cap training epochs (GUARD 20)");
  cmd->callback([o] { run(*o); });
}

GUARD_REGISTER_COMMAND(setup);

}  // namespace
