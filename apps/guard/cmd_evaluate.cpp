// guard evaluate: the comparison on a monitored-rollout file: results.json,
// report.md and the figures. guard report: report.md again from a results.json
// (after a change of the report's layout; nothing is recomputed).
#include <algorithm>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <memory>
#include <nlohmann/json.hpp>
#include <string>

#include "command.h"
#include "protocol_flags.h"
#include "guard/eval/figures.h"
#include "guard/eval/protocol.h"
#include "guard/eval/report.h"
#include "guard/eval/rollout_dataset.h"

namespace {

struct Options {
  std::string rollouts;
  std::string out = "guard_eval";
  std::string overhead;  // optional JSON from guard bench overhead
  std::uint64_t seed = 0;
  std::size_t budget = 6, guard_budget = 6;
  std::vector<std::string> methods;
  bool quick = false, no_ablations = false, no_figures = false;
  guard_cli::ProtocolFlags protocol;
};

// A JSON file; `where` prefixes both errors ("--overhead FILE" or the file), `expected` says what it should be.
nlohmann::json read_json_file(const std::string& path, const std::string& where, const std::string& expected) {
  std::ifstream f(path);
  if (!f) throw std::runtime_error(where + ": cannot read (expected " + expected + ")");
  try {
    return nlohmann::json::parse(f);
  } catch (const nlohmann::json::exception& e) {
    throw std::runtime_error(where + ": not valid JSON (" + e.what() + ")");
  }
}

void run(const Options& o) {
  namespace fs = std::filesystem;
  // everything that can fail without computing anything, first
  guard_cli::require_output_dir(o.out, "--out");
  const nlohmann::json overhead =
      o.overhead.empty() ? nlohmann::json()
                         : read_json_file(o.overhead, "--overhead " + o.overhead, "the JSON of guard bench overhead --json");
  // GUARD and the reference rows read only GUARD's streams: the baselines' inputs stay on disk
  guard::eval::DatasetOptions dopt;
  dopt.baselines = o.methods.empty() || std::any_of(o.methods.begin(), o.methods.end(), [](const std::string& m) {
                     return m != "guard" && m != "length" && m != "chance";
                   });
  auto data = guard::eval::read_rollout_dataset(o.rollouts, dopt);
  guard::eval::EvalConfig cfg;
  cfg.splits.seed = o.seed;
  cfg.budget = o.budget;
  cfg.guard_budget = o.guard_budget;
  cfg.methods = o.methods;
  cfg.table2 = cfg.embedding_target = cfg.leave_one_out = !o.no_ablations;
  if (o.quick) cfg.use_quick_budget();
  o.protocol.apply(cfg);
  cfg.log = [](const std::string& s) { std::fprintf(stderr, "guard evaluate: %s\n", s.c_str()); };
  std::fprintf(stderr, "guard evaluate: %zu rollouts from %s\n", data.set.size(), o.rollouts.c_str());
  std::vector<guard::eval::ScoreRow> scores;
  auto results = guard::eval::run_protocol(data, cfg, &scores);
  guard::eval::write_scores_jsonl((fs::path(o.out) / "scores.jsonl").string(), scores);
  if (!overhead.is_null()) results["overhead"] = overhead;
  guard_cli::write_text(fs::path(o.out) / "results.json", results.dump(2) + "\n");
  guard_cli::write_text(fs::path(o.out) / "report.md", guard::eval::render_report(results));
  if (!o.no_figures) {
    for (const auto& p : guard::eval::render_figures(results, data, (fs::path(o.out) / "figures").string())) {
      std::fprintf(stderr, "guard evaluate: wrote %s\n", p.c_str());
      results["figures"].push_back(fs::relative(p, o.out).string());
    }
    guard_cli::write_text(fs::path(o.out) / "results.json", results.dump(2) + "\n");
    guard_cli::write_text(fs::path(o.out) / "report.md", guard::eval::render_report(results));
  }
  std::printf("%s\n%s", guard::eval::render_table1(results).c_str(), guard::eval::render_online_summary(results).c_str());
  std::fprintf(stderr, "guard evaluate: wrote %s/results.json and %s/report.md\n", o.out.c_str(), o.out.c_str());
}

void report(const std::string& results_path, std::string out) {
  const nlohmann::json results =
      read_json_file(results_path, results_path, "results.json of guard evaluate or guard demo");
  if (!results.is_object() || !results.contains("methods"))
    throw std::runtime_error(results_path + ": field methods: missing (expected results.json of guard evaluate or guard demo)");
  if (out.empty()) out = (std::filesystem::path(results_path).parent_path() / "report.md").string();
  guard_cli::write_text(out, guard::eval::render_report(results));
  std::printf("%s\n%s", guard::eval::render_table1(results).c_str(), guard::eval::render_online_summary(results).c_str());
  std::fprintf(stderr, "guard report: wrote %s\n", out.c_str());
}

void setup(CLI::App& root) {
  auto rp = std::make_shared<std::pair<std::string, std::string>>();
  auto* rc = root.add_subcommand("report", "Render report.md (and print Table 1) again from a results.json; nothing is recomputed");
  rc->add_option("--results", rp->first, "results.json of guard evaluate or guard demo")->required()->check(CLI::ExistingFile);
  rc->add_option("--out", rp->second, "Report file (default: report.md beside results.json)");
  rc->callback([rp] { report(rp->first, rp->second); });

  auto o = std::make_shared<Options>();
  auto* cmd = root.add_subcommand("evaluate", "Compare GUARD with the baselines on a rollout file (task-held-out splits)");
  cmd->add_option("--rollouts", o->rollouts, "Monitored rollouts (guard rollout --out)")->required()->check(CLI::ExistingFile);
  cmd->add_option("--out", o->out, "Output folder (results.json, scores.jsonl, report.md, figures/)");
  cmd->add_option("--seed", o->seed, "Seed of the splits and the searches");
  cmd->add_option("--budget", o->budget, "Configurations tried per baseline");
  cmd->add_option("--guard-budget", o->guard_budget, "GUARD configurations tried");
  cmd->add_option("--methods", o->methods, "Only these methods (default: all)")->delimiter(',');
  cmd->add_option("--overhead", o->overhead, "JSON of guard bench overhead to include in the report");
  cmd->add_flag("--quick", o->quick, "Cap training epochs (reduced budget, recorded in results.json)");
  cmd->add_flag("--no-ablations", o->no_ablations, "Skip Table 2, leave-one-feature-out and the embedding target");
  cmd->add_flag("--no-figures", o->no_figures, "Do not draw the PNG figures");
  o->protocol.add_to(cmd);
  cmd->callback([o] { run(*o); });
}

GUARD_REGISTER_COMMAND(setup);

}  // namespace
