// guard bench evaluate: wall time of the full comparison protocol (every
// method, 3 splits, the ablations) on a synthetic 500-episode rollout file in
// the real layout.
#include <chrono>
#include <cstdio>
#include <filesystem>
#include <memory>
#include <nlohmann/json.hpp>

#include "command.h"
#include "guard/eval/figures.h"
#include "guard/eval/protocol.h"
#include "guard/eval/report.h"
#include "guard/testing/synthetic_rollouts.h"

namespace {

struct Options {
  int episodes_per_task = 50;
  std::size_t budget = 6, guard_budget = 6;
  bool quick = false, json = false, file_only = false;
  std::string keep;  // folder to keep the file, results and figures in
};

void run(const Options& o) {
  namespace fs = std::filesystem;
  const std::string dir = o.keep.empty() ? (fs::temp_directory_path() / "guard_bench_evaluate").string() : o.keep;
  fs::create_directories(dir);
  const std::string file = (fs::path(dir) / "synthetic_rollouts.h5").string();
  guard::eval::SyntheticRolloutConfig sc;
  sc.episodes_per_task = o.episodes_per_task;
  const int n = guard::eval::write_synthetic_rollouts(file, sc);
  if (o.file_only) {  // e.g. input for guard evaluate / guard slurm evaluate tests
    std::printf("%s\n", file.c_str());
    std::fprintf(stderr, "guard bench evaluate: %d synthetic episodes in %s\n", n, file.c_str());
    return;
  }
  const auto t0 = std::chrono::steady_clock::now();
  auto data = guard::eval::read_rollout_dataset(file);
  guard::eval::EvalConfig cfg;
  cfg.budget = o.budget;
  cfg.guard_budget = o.guard_budget;
  if (o.quick) cfg.use_quick_budget();
  nlohmann::json per_method = nlohmann::json::object();
  cfg.log = [&](const std::string& s) { std::fprintf(stderr, "guard bench evaluate: %s\n", s.c_str()); };
  auto results = guard::eval::run_protocol(data, cfg);
  const double total = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  for (auto it = results["methods"].begin(); it != results["methods"].end(); ++it) {
    double s = 0;
    for (const auto& run : it.value()["per_split"]) s += run.value("seconds", 0.0);
    per_method[it.key()] = s;
  }
  if (!o.keep.empty()) {
    guard_cli::write_text(fs::path(dir) / "results.json", results.dump(2));
    guard_cli::write_text(fs::path(dir) / "report.md", guard::eval::render_report(results));
    guard::eval::render_figures(results, data, (fs::path(dir) / "figures").string());
  } else {
    fs::remove_all(dir);
  }
  nlohmann::json out = {{"episodes", n}, {"total_s", total}, {"per_method_s", per_method},
                        {"budget", o.budget}, {"guard_budget", o.guard_budget}, {"quick", o.quick},
                        {"goal_s", 1200}};
  if (o.json) {
    std::printf("%s\n", out.dump(2).c_str());
  } else {
    std::printf("full protocol on %d synthetic episodes: %.1f s (goal <= 1200 s)\n", n, total);
    for (auto it = per_method.begin(); it != per_method.end(); ++it)
      std::printf("  %-14s %8.1f s\n", it.key().c_str(), it.value().get<double>());
  }
}

void setup(CLI::App& root) {
  auto o = std::make_shared<Options>();
  auto* cmd = guard_cli::bench_group(root).add_subcommand("evaluate", "Wall time of the full evaluation protocol on a synthetic rollout file");
  cmd->add_option("--episodes-per-task", o->episodes_per_task, "Synthetic episodes per task (10 tasks)")->check(guard_cli::Positive);
  cmd->add_option("--budget", o->budget, "Configurations per baseline");
  cmd->add_option("--guard-budget", o->guard_budget, "GUARD configurations");
  cmd->add_flag("--quick", o->quick, "Capped training epochs");
  cmd->add_option("--keep", o->keep, "Keep the file, results.json, report.md and figures in this folder");
  cmd->add_flag("--json", o->json, "Print JSON");
  cmd->add_flag("--file-only", o->file_only, "Write the synthetic rollout file into --keep, print its path and stop")
      ->needs(cmd->get_option("--keep"));
  cmd->callback([o] { run(*o); });
}

GUARD_REGISTER_COMMAND(setup);

}  // namespace
