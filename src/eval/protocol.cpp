#include "guard/eval/protocol.h"

#include <torch/torch.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <limits>
#include <memory>
#include <sstream>

#include "guard/baselines/failure_scorer.h"
#include "guard/baselines/grids.h"
#include "guard/baselines/guard_scorer.h"
#include "guard/detect/metrics.h"
#include "guard/probe/guard_probe.h"

namespace guard::eval {

namespace {

using nlohmann::json;
using baselines::FailureScorer;
const double kNaN = std::numeric_limits<double>::quiet_NaN();

json num(double x) { return std::isfinite(x) ? json(x) : json(nullptr); }

void say(const EvalConfig& cfg, const std::string& s) {
  if (cfg.log) cfg.log(s);
}

// One candidate configuration of a method.
struct Candidate {
  json description;
  std::function<std::unique_ptr<FailureScorer>()> make;
};

baselines::GuardScorerConfig guard_config_of(const SearchTrial& trial, const std::string& stream) {
  baselines::GuardScorerConfig c;
  c.model = trial.model;
  c.train = trial.train;
  c.stream = stream;
  return c;
}

std::vector<Candidate> candidates_for(const std::string& method, const EvalConfig& cfg, int data_k) {
  std::vector<Candidate> out;
  if (method == "guard") {
    SearchConfig sc;
    sc.budget = cfg.guard_budget;
    sc.seed = cfg.splits.seed;
    sc.base = cfg.guard_train;
    for (auto i : search_indices(cfg.guard_space, sc)) {
      const auto trial = search_trial(cfg.guard_space, i, sc);
      const auto gc = guard_config_of(trial, baselines::streams::kGuard);
      out.push_back({baselines::to_json(gc), [gc] { return std::make_unique<baselines::GuardScorer>(gc); }});
    }
    return out;
  }
  auto grid = baselines::hyperparameter_grid(method);
  if (grid.empty()) grid.push_back(json::object());
  const std::size_t n = std::min(cfg.budget, grid.size());
  for (std::size_t k = 0; k < n; ++k) {
    json point = grid[(k * grid.size()) / n];  // evenly strided, first point included
    if (cfg.overrides.contains(method)) point.update(cfg.overrides[method]);
    // STAC compares the overlap of consecutive chunks: k = the policy's executed actions per chunk.
    if ((method == "stac" || method == "stac_single") && data_k > 0 && !point.contains("execution_horizon"))
      point["execution_horizon"] = data_k;
    out.push_back({point, [method, point] { return baselines::make_scorer(method, point); }});
  }
  return out;
}

json metrics_json(const baselines::ScorerEvaluation& e) {
  return {{"roc_auc", num(e.roc_auc)},
          {"tpr", num(e.tpr)},
          {"tnr", num(e.tnr)},
          {"balanced_accuracy", num(e.balanced_accuracy)},
          {"detection_time", num(e.mean_detection_time)}};
}

json detection_json(const DetectionMetrics& m) {
  return {{"tpr", num(m.tpr)},
          {"tnr", num(m.tnr)},
          {"balanced_accuracy", num(m.balanced_accuracy)},
          {"detection_time", num(m.mean_detection_time)}};
}

double auc_or_nan(const FailureScorer& s, const baselines::RolloutSet& set, const std::vector<std::size_t>& idx) {
  try {
    return baselines::evaluate_scorer(s, set, idx).roc_auc;
  } catch (const std::exception&) {
    return kNaN;
  }
}

// GUARD's thresholded metrics at one alpha, from its fitted detector.
DetectionMetrics guard_at_alpha(const baselines::GuardScorer& g, const baselines::RolloutSet& set,
                                const std::vector<std::size_t>& idx, double alpha) {
  std::vector<AlarmResult> alarms;
  std::vector<int> labels;
  for (auto i : idx) {
    alarms.push_back(g.detector()->alarm(g.to_episode(set.rollouts[i]), alpha));
    labels.push_back(set.rollouts[i].failed ? 1 : 0);
  }
  return detection_metrics(alarms, labels);
}

// Mean and sample std over splits of the numeric leaves of the first run
// (NaN/null leaves and missing ones are left out of that leaf's statistics).
json aggregate(const std::vector<json>& runs) {
  json mean = json::object(), sd = json::object();
  if (runs.empty()) return {{"mean", mean}, {"std", sd}};
  std::function<void(const json&, const json::json_pointer&)> walk = [&](const json& j, const json::json_pointer& at) {
    for (auto it = j.begin(); it != j.end(); ++it) {
      if (it.key() == "config" || it.key() == "search") continue;  // not averaged
      const auto ptr = at / it.key();
      if (it->is_object()) {
        walk(*it, ptr);
        continue;
      }
      if (!it->is_number() && !it->is_null()) continue;
      std::vector<double> xs;
      for (const auto& r : runs)
        if (r.contains(ptr) && r[ptr].is_number()) xs.push_back(r[ptr].get<double>());
      double m = kNaN, s = kNaN;
      if (!xs.empty()) {
        m = 0;
        for (double x : xs) m += x;
        m /= static_cast<double>(xs.size());
        if (xs.size() > 1) {
          s = 0;
          for (double x : xs) s += (x - m) * (x - m);
          s = std::sqrt(s / static_cast<double>(xs.size() - 1));
        }
      }
      mean[ptr] = num(m);
      sd[ptr] = num(s);
    }
  };
  const json* shape = &runs.front();
  for (const auto& r : runs)
    if (r.contains("seen")) { shape = &r; break; }
  walk(*shape, json::json_pointer());
  return {{"mean", mean}, {"std", sd}};
}

}  // namespace

std::vector<std::string> EvalConfig::problems() const {
  std::vector<std::string> out;
  const auto known = baselines::scorer_methods();
  for (const auto& m : methods)
    if (std::find(known.begin(), known.end(), m) == known.end()) out.push_back("evaluate: unknown method '" + m + "'");
  for (double a : alphas)
    if (!(a > 0 && a < 1)) out.push_back("evaluate: alpha " + std::to_string(a) + " outside (0, 1)");
  for (double a : alpha_sweep)
    if (!(a > 0 && a < 1)) out.push_back("evaluate: alpha_sweep value " + std::to_string(a) + " outside (0, 1)");
  if (budget < 1 || guard_budget < 1) out.push_back("evaluate: budgets must be >= 1");
  for (const auto& p : guard_space.problems()) out.push_back("evaluate: guard search space: " + p);
  return out;
}

void EvalConfig::use_quick_budget() {
  guard_train.max_epochs = 20;
  overrides = {{"safe_lstm", {{"epochs", 100}}}, {"safe_mlp", {{"epochs", 100}}}, {"logpzo", {{"epochs", 50}}},
               {"fiper", {{"max_epochs", 30}, {"target_hidden", {256, 256}}, {"predictor_hidden", {256, 256, 256}}, {"rnd_out", 64}}}};
}

json run_protocol(const RolloutDataset& data, const EvalConfig& cfg) {
  const auto problems = cfg.problems();
  if (!problems.empty()) throw std::invalid_argument(problems.front());
  const auto& set = data.set;
  const auto splits = make_splits(set, cfg.splits);
  const std::vector<std::string> methods = cfg.methods.empty() ? baselines::scorer_methods() : cfg.methods;

  json out;
  // dataset summary: per-task success
  {
    json per_task = json::object();
    int succ = 0;
    for (const auto& r : set.rollouts) {
      const std::string name = r.task_id < static_cast<int>(data.task_names.size()) ? data.task_names[r.task_id] : std::to_string(r.task_id);
      auto& e = per_task[name];
      if (e.is_null()) e = {{"task_id", r.task_id}, {"episodes", 0}, {"successes", 0}};
      e["episodes"] = e["episodes"].get<int>() + 1;
      e["successes"] = e["successes"].get<int>() + (r.failed ? 0 : 1);
      succ += r.failed ? 0 : 1;
    }
    for (auto& [k, v] : per_task.items()) v["success_rate"] = v["successes"].get<double>() / v["episodes"].get<double>();
    out["dataset"] = {{"episodes", set.size()},
                      {"success_rate", double(succ) / set.size()},
                      {"per_task", per_task},
                      {"variants", data.variants},
                      {"default_variant", data.default_variant}};
  }
  out["protocol"] = {{"n_splits", cfg.splits.n_splits},
                     {"n_unseen", cfg.splits.n_unseen},
                     {"train_fraction", cfg.splits.train_fraction},
                     {"seed", cfg.splits.seed},
                     {"budget", cfg.budget},
                     {"guard_budget", cfg.guard_budget},
                     {"alphas", cfg.alphas},
                     {"overrides", cfg.overrides},
                     {"selection", "eval-seen ROC-AUC; threshold calibrated on eval-seen successes"}};
  for (const auto& sp : splits)
    out["splits"].push_back({{"index", sp.index},
                             {"seen_tasks", sp.seen_tasks},
                             {"unseen_tasks", sp.unseen_tasks},
                             {"n_train", sp.train.size()},
                             {"n_eval_seen", sp.eval_seen.size()},
                             {"n_eval_unseen", sp.eval_unseen.size()}});

  std::vector<baselines::GuardScorerConfig> guard_chosen(splits.size());
  for (const auto& method : methods) {
    std::vector<json> runs;
    for (const auto& sp : splits) {
      const auto t0 = std::chrono::steady_clock::now();
      json run;
      std::unique_ptr<FailureScorer> best;
      double best_auc = -1;
      json search = json::array();
      for (const auto& c : candidates_for(method, cfg, data.n_action_steps)) {
        std::unique_ptr<FailureScorer> s;
        double auc = kNaN;
        std::string error;
        try {
          s = c.make();
          s->fit(set, sp.train);
          auc = auc_or_nan(*s, set, sp.eval_seen);
        } catch (const std::exception& e) {
          error = e.what();
        }
        search.push_back({{"config", c.description}, {"eval_seen_auc", num(auc)}, {"error", error}});
        if (s && std::isfinite(auc) && auc > best_auc) {
          best_auc = auc;
          best = std::move(s);
        }
      }
      run["search"] = search;
      if (!best) {
        run["error"] = "every configuration failed";
        say(cfg, method + " split " + std::to_string(sp.index) + ": every configuration failed");
        runs.push_back(run);
        continue;
      }
      run["config"] = best->config();
      try {
        best->calibrate(set, sp.eval_seen);
      } catch (const std::exception& e) {
        run["calibration_error"] = e.what();
      }
      baselines::ScorerEvaluation seen, unseen;
      seen = baselines::evaluate_scorer(*best, set, sp.eval_seen);
      unseen = baselines::evaluate_scorer(*best, set, sp.eval_unseen);
      run["seen"] = metrics_json(seen);
      run["unseen"] = metrics_json(unseen);
      if (method == "guard") {
        auto* g = dynamic_cast<baselines::GuardScorer*>(best.get());
        if (g) guard_chosen[static_cast<std::size_t>(sp.index)] = g->settings();
        if (g && g->detector()) {
          const auto& band = g->detector()->band();
          for (double a : cfg.alphas) {
            const std::string key = std::to_string(a).substr(0, 4);
            // The band's order statistic: with n calibration curves every alpha below
            // 1/(n+1) picks the largest score, so neighbouring alphas can alarm alike.
            run["alphas"][key] = {{"seen", detection_json(guard_at_alpha(*g, set, sp.eval_seen, a))},
                                  {"unseen", detection_json(guard_at_alpha(*g, set, sp.eval_unseen, a))},
                                  {"band", {{"n_calibration", band.n()},
                                            {"k_alpha", band.k_alpha(a)},
                                            {"lambda", num(band.lambda(a))}}}};
          }
          for (double a : cfg.alpha_sweep) {
            const std::string key = std::to_string(a).substr(0, 4);
            run["alpha_sweep"][key] = {{"seen", detection_json(guard_at_alpha(*g, set, sp.eval_seen, a))},
                                       {"unseen", detection_json(guard_at_alpha(*g, set, sp.eval_unseen, a))}};
          }
        }
      }
      run["seconds"] = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
      std::ostringstream os;
      os << method << " split " << sp.index << ": seen AUC " << run["seen"]["roc_auc"].dump() << ", unseen AUC "
         << run["unseen"]["roc_auc"].dump() << " (" << search.size() << " configs, " << run["seconds"].get<double>()
         << " s)";
      say(cfg, os.str());
      runs.push_back(run);
    }
    out["methods"][method] = {{"per_split", runs}};
    out["methods"][method].update(aggregate(runs));
  }

  // GUARD's variants: each split's chosen configuration (its full settings, so on the default
  // stream the refit reproduces Table 1's fit), trained again on another stream.
  const bool have_guard = std::find(methods.begin(), methods.end(), "guard") != methods.end();
  auto variant_runs = [&](const std::string& stream, const FeatureLayout& layout) {
    std::vector<json> runs;
    for (const auto& sp : splits) {
      auto gc = guard_chosen[static_cast<std::size_t>(sp.index)];
      gc.stream = stream;
      gc.layout = layout;
      gc.train.targets.lse_index = layout.lse_index;  // the targets read b_t where this stream has it
      json run;
      try {
        baselines::GuardScorer s(gc);
        s.fit(set, sp.train);
        run["seen"] = {{"roc_auc", num(auc_or_nan(s, set, sp.eval_seen))}};
        run["unseen"] = {{"roc_auc", num(auc_or_nan(s, set, sp.eval_unseen))}};
      } catch (const std::exception& e) {
        run["error"] = e.what();
      }
      runs.push_back(run);
    }
    json j = {{"per_split", runs}};
    j.update(aggregate(runs));
    return j;
  };
  if (have_guard && cfg.table2) {
    for (const auto& v : data.variants) {
      if (v.rfind("kv_", 0) != 0) continue;
      say(cfg, "table 2: " + v);
      out["table2"][v] = variant_runs(variant_stream(v), FeatureLayout{});
    }
  }
  if (have_guard && cfg.embedding_target) {
    for (const auto& v : data.variants) {
      if (v.rfind("emb_", 0) != 0) continue;
      say(cfg, "saliency target: " + v);
      out["saliency_target"][v] = variant_runs(variant_stream(v), FeatureLayout{});
    }
    // The KV-cache row is the same refit as Table 2's default row.
    if (out.contains("saliency_target")) {
      const std::string kv = data.default_variant.empty() ? "kv_top_10" : data.default_variant;
      out["saliency_target"][kv] = out.contains("table2") && out["table2"].contains(kv)
                                       ? out["table2"][kv]
                                       : variant_runs(variant_stream(kv), FeatureLayout{});
    }
  }
  if (have_guard && cfg.leave_one_out) {
    for (int f = 0; f < static_cast<int>(kGuardFeatureNames.size()); ++f) {
      FeatureLayout layout;
      auto shift = [f](int idx) { return idx == f ? -1 : (idx > f ? idx - 1 : idx); };
      layout.calibration_index = shift(kGuardFeatureC);
      layout.lse_index = shift(kGuardFeatureB);
      say(cfg, std::string("leave one out: -") + kGuardFeatureNames[f]);
      out["leave_one_out"][kGuardFeatureNames[f]] = variant_runs(drop_feature_stream(f), layout);
    }
  }
  return out;
}

}  // namespace guard::eval
