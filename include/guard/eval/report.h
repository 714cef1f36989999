// report.md and the figures from results.json (run_protocol's output).
#pragma once

#include <nlohmann/json.hpp>
#include <string>
#include <utility>
#include <vector>

namespace guard::eval {

// Display names of the methods, in the paper's table order.
std::string method_display_name(const std::string& method);

// The Markdown report: Table 1 (seen/unseen ROC-AUC, best bold, second
// underlined, averages), online detection at each alpha and the baselines'
// own thresholds, Table 2, leave-one-feature-out, KV vs embedding target,
// the alpha sweep, the overhead table (when results has "overhead") and the
// policy's per-task success.
std::string render_report(const nlohmann::json& results);

// Table 1 alone, as printed by guard evaluate / guard demo.
std::string render_table1(const nlohmann::json& results);
// The paper's Table 1 layout over several policies: one row per method, one column block
// (seen-test, unseen, average of the headline metric, mean ± sd over splits) per policy, best
// and second best marked within each column, the reference rows unranked, and per block the
// policy identity, episodes, success rate and GUARD's unseen lead over the best other detector.
// blocks: (label, results.json) in column order. Throws naming the label when a results object
// lacks its methods or the blocks use different headline metrics.
std::string render_table1_by_policy(const std::vector<std::pair<std::string, nlohmann::json>>& blocks);
// The online-detection summary alone.
std::string render_online_summary(const nlohmann::json& results);
// The overhead table (FLOPs per stage, FLOP and wall-clock ratios) from
// results["overhead"]: {"policy", "runs": [timing_to_json...], "reference_flops":
// {name: flops_to_json}, "reps", "blas", "threads"}; other JSON is shown as is.
std::string render_overhead(const nlohmann::json& overhead);

}  // namespace guard::eval
