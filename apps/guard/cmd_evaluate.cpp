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
#include <unistd.h>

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
  // The search spread over processes (guard slurm evaluate): --list-units, --unit K, --partials DIR.
  std::size_t configs_per_unit = 0;
  bool list_units = false, list_variant_units = false;
  long long unit = -1, variant_unit = -1;
  std::string partials;
};

std::string unit_file(const std::string& dir, const char* kind, std::size_t k) {
  return (std::filesystem::path(dir) / (std::string(kind) + "-" + std::to_string(k) + ".json")).string();
}

// Every unit-*.json of a partials folder, each named for the merge's errors.
std::vector<guard::eval::SearchPartial> read_partials(const std::string& dir) {
  namespace fs = std::filesystem;
  if (!fs::is_directory(dir)) throw std::runtime_error("--partials " + dir + ": not a folder (expected guard evaluate --unit's output folder)");
  std::vector<std::string> files;
  for (const auto& e : fs::directory_iterator(dir)) {
    const auto name = e.path().filename().string();
    if ((name.rfind("unit-", 0) == 0 || name.rfind("variant-", 0) == 0) && e.path().extension() == ".json")
      files.push_back(e.path().string());
  }
  std::sort(files.begin(), files.end());
  std::vector<guard::eval::SearchPartial> out;
  for (const auto& f : files) {
    std::ifstream in(f);
    try {
      out.push_back({f, nlohmann::json::parse(in)});
    } catch (const nlohmann::json::exception& e) {
      throw std::runtime_error(f + ": not valid JSON (" + e.what() + "; rerun its unit)");
    }
  }
  return out;
}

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
  const bool one_unit = o.unit >= 0 || o.variant_unit >= 0 || o.list_units || o.list_variant_units;  // no report
  if (o.unit >= 0 && o.partials.empty()) throw std::invalid_argument("--unit needs --partials DIR (where its result goes)");
  if (o.variant_unit >= 0 && o.partials.empty())
    throw std::invalid_argument("--variant-unit needs --partials DIR (the search units' results; its result goes there)");
  // everything that can fail without computing anything, first
  if (one_unit) guard_cli::require_output_dir(o.partials.empty() ? fs::path(".") : fs::path(o.partials), "--partials");
  else guard_cli::require_output_dir(o.out, "--out");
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
  if (o.list_units) {
    const auto units = guard::eval::search_units(data, cfg, o.configs_per_unit);
    for (std::size_t k = 0; k < units.size(); ++k)
      std::fprintf(stderr, "guard evaluate: unit %zu: %s split %d, configurations %zu-%zu\n", k, units[k].method.c_str(),
                   units[k].split, units[k].first, units[k].first + units[k].count - 1);
    std::printf("%zu\n", units.size());
    return;
  }
  if (o.list_variant_units) {
    std::printf("%zu\n", guard::eval::variant_unit_count(data, cfg));
    return;
  }
  if (o.unit >= 0 || o.variant_unit >= 0) {
    const bool variant = o.variant_unit >= 0;
    const auto k = static_cast<std::size_t>(variant ? o.variant_unit : o.unit);
    const auto path = unit_file(o.partials, variant ? "variant" : "unit", k);
    auto partial = variant ? guard::eval::run_variant_unit(data, cfg, read_partials(o.partials), k)
                           : guard::eval::run_search_unit(data, cfg, o.configs_per_unit, k);
    // written whole under a temporary name, then renamed: a killed unit leaves no partial behind
    const auto tmp = path + ".tmp-" + std::to_string(::getpid());
    guard_cli::write_text(tmp, partial.dump() + "\n");
    fs::rename(tmp, path);
    std::fprintf(stderr, "guard evaluate: wrote %s\n", path.c_str());
    return;
  }
  std::vector<guard::eval::ScoreRow> scores;
  auto results = o.partials.empty() ? guard::eval::run_protocol(data, cfg, &scores)
                                    : guard::eval::run_protocol(data, cfg, &scores, read_partials(o.partials));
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

nlohmann::json read_results(const std::string& results_path) {
  const nlohmann::json results =
      read_json_file(results_path, results_path, "results.json of guard evaluate or guard demo");
  if (!results.is_object() || !results.contains("methods"))
    throw std::runtime_error(results_path + ": field methods: missing (expected results.json of guard evaluate or guard demo)");
  return results;
}

struct ReportOptions {
  std::vector<std::string> results, labels;
  std::string out;
};

void report(const ReportOptions& o) {
  if (o.results.size() == 1) {
    const auto results = read_results(o.results[0]);
    const std::string out =
        o.out.empty() ? (std::filesystem::path(o.results[0]).parent_path() / "report.md").string() : o.out;
    guard_cli::write_text(out, guard::eval::render_report(results));
    std::printf("%s\n%s", guard::eval::render_table1(results).c_str(), guard::eval::render_online_summary(results).c_str());
    std::fprintf(stderr, "guard report: wrote %s\n", out.c_str());
    return;
  }
  // several results: Table 1 with one column block per policy
  if (o.out.empty()) throw std::invalid_argument("--out: required with more than one --results (the combined Table 1)");
  if (!o.labels.empty() && o.labels.size() != o.results.size())
    throw std::invalid_argument("--label: " + std::to_string(o.labels.size()) + " labels for " + std::to_string(o.results.size()) +
                                " --results (expected one per results file, or none)");
  std::vector<std::pair<std::string, nlohmann::json>> blocks;
  for (std::size_t i = 0; i < o.results.size(); ++i) {
    auto r = read_results(o.results[i]);
    std::string label = !o.labels.empty() ? o.labels[i]
                        : r.contains("dataset") && r["dataset"].contains("policy")
                            ? r["dataset"]["policy"].get<std::string>()
                            : o.results[i];
    blocks.emplace_back(label, std::move(r));
  }
  std::string md = "# Table 1 by policy\n\n";
  for (std::size_t i = 0; i < o.results.size(); ++i) md += "- " + blocks[i].first + ": `" + o.results[i] + "`\n";
  md += "\n" + guard::eval::render_table1_by_policy(blocks);
  guard_cli::write_text(o.out, md);
  std::printf("%s", md.c_str());
  std::fprintf(stderr, "guard report: wrote %s\n", o.out.c_str());
}

void setup(CLI::App& root) {
  auto rp = std::make_shared<ReportOptions>();
  auto* rc = root.add_subcommand("report",
                                 "Render report.md (and print Table 1) again from a results.json; with several, Table 1 "
                                 "with one column block per policy; nothing is recomputed");
  rc->add_option("--results", rp->results, "results.json of guard evaluate or guard demo (repeat for one block per policy)")
      ->required()
      ->check(CLI::ExistingFile);
  rc->add_option("--label", rp->labels, "Block names, one per --results (default: the policy identity recorded in each)");
  rc->add_option("--out", rp->out, "Report file (default: report.md beside results.json; required with several --results)");
  rc->callback([rp] { report(*rp); });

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
  auto* list = cmd->add_flag("--list-units", o->list_units,
                             "Print the number of search units (the search spread over processes) and exit");
  cmd->add_option("--configs-per-unit", o->configs_per_unit,
                  "Configurations of one method's search on one split per unit (0: the whole search)");
  cmd->add_option("--unit", o->unit, "Run only search unit K, writing PARTIALS/unit-K.json (guard slurm evaluate)")
      ->check(guard_cli::NonNegative)
      ->excludes(list);
  auto* list_variants = cmd->add_flag("--list-variant-units", o->list_variant_units,
                                      "Print the number of GUARD's variant units (one variant on one split) and exit");
  cmd->add_option("--variant-unit", o->variant_unit,
                  "Run only variant unit K from the search units' results in --partials, writing PARTIALS/variant-K.json")
      ->check(guard_cli::NonNegative)
      ->excludes(list)
      ->excludes(list_variants);
  cmd->add_option("--partials", o->partials,
                  "Folder of the units' results: with --unit, where it goes; alone, merge them instead of searching");
  cmd->callback([o] { run(*o); });
}

GUARD_REGISTER_COMMAND(setup);

}  // namespace
