#include "guard/eval/protocol.h"

#include <torch/torch.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <fstream>
#include <limits>
#include <map>
#include <memory>
#include <mutex>
#include <numeric>
#include <set>
#include <thread>

#include "guard/baselines/failure_scorer.h"
#include "guard/baselines/grids.h"
#include "guard/baselines/guard_scorer.h"
#include "guard/baselines/reference_scorers.h"
#include "guard/detect/feature_layout.h"
#include "guard/detect/metrics.h"
#include "guard/eval/statistics.h"
#include "guard/probe/guard_probe.h"
#include "guard/sim/tasks.h"

namespace guard::eval {

namespace {

using nlohmann::json;
using baselines::FailureScorer;
using baselines::RolloutFeatures;
using baselines::RolloutSet;
const double kNaN = std::numeric_limits<double>::quiet_NaN();

json num(double x) { return std::isfinite(x) ? json(x) : json(nullptr); }

void say(const EvalConfig& cfg, const std::string& s) {
  if (cfg.log) cfg.log(s);
}

// GUARD's first post-calibration step t0 of a rollout (every method's earliest alarm step).
std::size_t first_alarm_step(const RolloutFeatures& r) { return post_calibration_start(r.calib); }

// A task's name, or its id where the file names none.
std::string task_name_of(const RolloutDataset& data, int id) {
  return id >= 0 && id < static_cast<int>(data.task_names.size()) && !data.task_names[id].empty() ? data.task_names[id]
                                                                                                  : std::to_string(id);
}

// Runs fn(0..n-1) on `jobs` threads (in order on the calling thread when jobs == 1), each
// with `threads` libtorch intra-op threads (0: as set); rethrows the first error.
void parallel_splits(std::size_t n, int jobs, int threads, const std::function<void(std::size_t)>& fn) {
  // 0 = the caller's count, which a new thread would not inherit (OpenMP keeps it per thread)
  if (threads <= 0) threads = at::get_num_threads();
  at::set_num_threads(threads);
  if (jobs <= 1) {
    for (std::size_t i = 0; i < n; ++i) fn(i);
    return;
  }
  std::atomic<std::size_t> next{0};
  std::vector<std::exception_ptr> errors(static_cast<std::size_t>(jobs));
  std::vector<std::thread> pool;
  for (int w = 0; w < jobs; ++w)
    pool.emplace_back([&, w] {
      try {
        at::set_num_threads(threads);  // per thread (OpenMP keeps it per thread)
        for (std::size_t i = next++; i < n; i = next++) fn(i);
      } catch (...) {
        errors[static_cast<std::size_t>(w)] = std::current_exception();
      }
    });
  for (auto& t : pool) t.join();
  for (auto& e : errors)
    if (e) std::rethrow_exception(e);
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
    for (const auto& gc : guard_search_configs(cfg))
      out.push_back({baselines::to_json(gc), [gc] { return std::make_unique<baselines::GuardScorer>(gc); }});
    return out;
  }
  const auto refs = baselines::reference_methods();
  auto grid = std::find(refs.begin(), refs.end(), method) != refs.end() ? std::vector<json>{json::object()}
                                                                       : baselines::hyperparameter_grid(method);
  if (grid.empty()) grid.push_back(json::object());
  const std::size_t n = std::min(cfg.budget, grid.size());
  for (std::size_t k = 0; k < n; ++k) {
    json point = grid[(k * grid.size()) / n];  // evenly strided, first point included
    if (cfg.overrides.contains(method)) point.update(cfg.overrides[method]);
    if (cfg.optimizer_steps > 0 && baselines::is_learned(method)) point["max_steps"] = cfg.optimizer_steps;
    // STAC compares the overlap of consecutive chunks: k = the policy's executed actions per chunk.
    if ((method == "stac" || method == "stac_single") && data_k > 0 && !point.contains("execution_horizon"))
      point["execution_horizon"] = data_k;
    out.push_back({point, [method, point] { return baselines::make_scorer(method, point); }});
  }
  return out;
}

// The training budget of a method's search: configurations x their optimiser-step and epoch caps.
json budget_of(const std::string& method, const std::vector<Candidate>& cands, int optimizer_steps) {
  json epochs = json::array();
  for (const auto& c : cands) {
    const auto& d = c.description;
    if (d.contains("max_epochs")) epochs.push_back(d["max_epochs"]);
    else if (d.contains("epochs")) epochs.push_back(d["epochs"]);
  }
  json b = {{"configurations", cands.size()}};
  if (!epochs.empty()) b["epochs"] = epochs;
  if (optimizer_steps > 0 && (method == "guard" || baselines::is_learned(method)))
    b["optimizer_steps_per_configuration"] = optimizer_steps;
  if (method == "length" || method == "chance") b["note"] = "nothing is learned";
  return b;
}

// Balanced accuracy within tasks of some alarms (statistics.h), NaN without alarms.
double within_task_ba(const std::vector<AlarmResult>& alarms, const RolloutSet& set, const std::vector<std::size_t>& idx) {
  if (alarms.empty()) return kNaN;  // not calibrated
  if (alarms.size() != idx.size())
    throw std::logic_error("within_task_ba: " + std::to_string(alarms.size()) + " alarms for " + std::to_string(idx.size()) + " episodes");
  std::vector<bool> a;
  std::vector<int> y, task;
  for (std::size_t k = 0; k < idx.size(); ++k) {
    a.push_back(alarms[k].alarm);
    y.push_back(set.rollouts[idx[k]].failed ? 1 : 0);
    task.push_back(set.rollouts[idx[k]].task_id);
  }
  return within_task_balanced_accuracy(a, y, task);
}

json detection_json(const DetectionMetrics& m, double ba_within) {
  return {{"tpr", num(m.tpr)},
          {"tnr", num(m.tnr)},
          {"balanced_accuracy", num(m.balanced_accuracy)},
          {"balanced_accuracy_within_task", num(ba_within)},
          {"detection_time", num(m.mean_detection_time)}};
}

// Scores and metrics of one scorer on some episodes of a set.
struct PartResult {
  baselines::ScorerEvaluation ev;
  ScoredEpisodes scored;
  double within_auc = kNaN;
  double within_ba = kNaN;  // balanced accuracy within tasks (NaN when uncalibrated)
};

PartResult evaluate_part(const FailureScorer& s, const RolloutSet& set, const std::vector<std::size_t>& idx) {
  PartResult p;
  p.ev = baselines::evaluate_scorer(s, set, idx, first_alarm_step);
  p.scored.scores = p.ev.episode_scores;
  for (auto i : idx) {
    p.scored.labels.push_back(set.rollouts[i].failed ? 1 : 0);
    p.scored.tasks.push_back(set.rollouts[i].task_id);
  }
  p.within_auc = within_task_auc(p.scored.scores, p.scored.labels, p.scored.tasks);
  p.within_ba = within_task_ba(p.ev.alarms, set, idx);
  return p;
}

json part_json(const PartResult& p) {
  return {{"roc_auc", num(p.ev.roc_auc)},
          {"within_task_auc", num(p.within_auc)},
          {"tpr", num(p.ev.tpr)},
          {"tnr", num(p.ev.tnr)},
          {"balanced_accuracy", num(p.ev.balanced_accuracy)},
          {"balanced_accuracy_within_task", num(p.within_ba)},
          {"detection_time", num(p.ev.mean_detection_time)},
          {"n", p.scored.scores.size()}};
}

// Both ROC-AUCs of a scorer's episode scores on some episodes, from one scoring pass.
struct Aucs {
  double pooled = kNaN, within = kNaN;  // NaN where a class is missing or scoring fails
  json to_json() const { return {{"roc_auc", num(pooled)}, {"within_task_auc", num(within)}}; }
};

Aucs aucs_of(const FailureScorer& s, const RolloutSet& set, const std::vector<std::size_t>& idx) {
  Aucs a;
  try {
    std::vector<double> q;
    std::vector<int> y, task;
    for (auto i : idx) {
      q.push_back(s.episode_score(set.rollouts[i]));
      y.push_back(set.rollouts[i].failed ? 1 : 0);
      task.push_back(set.rollouts[i].task_id);
    }
    const bool both = std::count(y.begin(), y.end(), 1) > 0 && std::count(y.begin(), y.end(), 0) > 0;
    if (both) a.pooled = roc_auc(q, y);
    a.within = within_task_auc(q, y, task);
  } catch (const std::exception&) {
  }
  return a;
}

// GUARD's thresholded metrics at one alpha, from its fitted detector (detection_json's object).
json guard_at_alpha(const baselines::GuardScorer& g, const RolloutSet& set, const std::vector<std::size_t>& idx,
                    double alpha) {
  std::vector<AlarmResult> alarms;
  std::vector<int> labels;
  for (auto i : idx) {
    alarms.push_back(g.detector()->alarm(set.rollouts[i], g.settings().stream, alpha));
    labels.push_back(set.rollouts[i].failed ? 1 : 0);
  }
  return detection_json(detection_metrics(alarms, labels), within_task_ba(alarms, set, idx));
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
    if (r.contains("unseen")) { shape = &r; break; }
  walk(*shape, json::json_pointer());
  return {{"mean", mean}, {"std", sd}};
}

json interval_json(const Interval& i) {
  return {{"estimate", num(i.estimate)}, {"lo", num(i.lo)}, {"hi", num(i.hi)}, {"n_resamples", i.n_resamples}};
}

std::string alpha_key(double a) { return std::to_string(a).substr(0, 4); }

// The evaluation sets: `full` keeps the kept episodes whole, `view` cuts each at its task's
// horizon (the headline); both index the same episodes.
struct Views {
  RolloutSet full, view;
  std::vector<std::size_t> file_index;  // view/full index -> index in the dataset
};

// Everything the search and the report share, from the data and the settings alone:
// results.json's header (dataset, horizons, protocol, splits), the evaluation views, the
// splits and the methods in their order.
struct Prepared {
  json header;
  Views v;
  std::vector<TaskSplit> splits;
  std::vector<std::string> methods;
};

Prepared prepare(const RolloutDataset& data, const EvalConfig& cfg) {
  Prepared p;
  auto& methods = p.methods;
  methods = cfg.methods;
  if (methods.empty()) {
    methods = baselines::reference_methods();
    for (const auto& m : baselines::scorer_methods()) methods.push_back(m);
  }
  auto task_name = [&](int id) { return task_name_of(data, id); };

  json& out = p.header;
  // dataset summary: per-task success
  {
    json per_task = json::object();
    int succ = 0;
    for (const auto& r : data.set.rollouts) {
      auto& e = per_task[task_name(r.task_id)];
      if (e.is_null()) e = {{"task_id", r.task_id}, {"episodes", 0}, {"successes", 0}};
      e["episodes"] = e["episodes"].get<int>() + 1;
      e["successes"] = e["successes"].get<int>() + (r.failed ? 0 : 1);
      succ += r.failed ? 0 : 1;
    }
    for (auto& [k, v] : per_task.items()) v["success_rate"] = v["successes"].get<double>() / v["episodes"].get<double>();
    out["dataset"] = {{"episodes", data.set.size()},
                      {"success_rate", double(succ) / data.set.size()},
                      {"per_task", per_task},
                      {"variants", data.variants},
                      {"default_variant", data.default_variant},
                      {"n_action_steps", data.n_action_steps}};
    // the policy identity from the run fingerprint (absent in files written before it)
    if (!data.fingerprint.empty()) {
      const json fp = json::parse(data.fingerprint, nullptr, false);
      if (fp.is_object() && fp.contains("policy") && fp["policy"].is_string()) out["dataset"]["policy"] = fp["policy"];
      if (fp.is_object() && fp.contains("suite") && fp["suite"].is_string()) out["dataset"]["suite"] = fp["suite"];
    }
  }

  // horizons: each task's cut, GUARD's first alarm step, the monitored horizon; short tasks left out
  Views& v = p.v;
  {
    std::set<int> excluded;
    json hz = json::object();
    const auto horizons = task_horizons(data.set);
    std::map<int, std::size_t> cut;
    for (const auto& h : horizons) {
      cut[h.task_id] = h.cut;
      const bool keep = static_cast<int>(h.monitored) >= cfg.min_monitored;
      if (!keep) excluded.insert(h.task_id);
      hz[task_name(h.task_id)] = {{"task_id", h.task_id},
                                  {"cut", h.cut},
                                  {"first_alarm_step", h.first_alarm_step},
                                  {"monitored", h.monitored},
                                  {"included", keep}};
    }
    for (std::size_t i = 0; i < data.set.rollouts.size(); ++i) {
      const auto& r = data.set.rollouts[i];
      if (excluded.count(r.task_id)) continue;
      v.full.rollouts.push_back(r);
      v.view.rollouts.push_back(cfg.horizon == Horizon::kTaskMin ? r.prefix(cut[r.task_id]) : r);
      v.file_index.push_back(i);
    }
    if (v.full.rollouts.empty()) throw std::invalid_argument("evaluate: every task is monitored for fewer than " +
                                                             std::to_string(cfg.min_monitored) + " chunk steps");
    json names = json::array();
    for (int t : excluded) names.push_back(task_name(t));
    out["horizons"] = {{"per_task", hz},
                       {"excluded_tasks", names},
                       {"min_monitored", cfg.min_monitored},
                       {"rule", cfg.horizon == Horizon::kTaskMin
                                    ? "every episode scored on chunk steps t < its task's shortest episode (SAFE's task_min_step); "
                                      "alarms from the first step after GUARD's calibration window, for every method"
                                    : "every episode scored on all its steps (leaks episode length)"}};
  }
  const auto& full = v.full;
  SplitConfig split_cfg = cfg.splits;
  if (cfg.hold_out == "skills") {
    split_cfg.task_groups.clear();
    for (const auto& r : full.rollouts)
      if (!split_cfg.task_groups.count(r.task_id)) {
        try {
          split_cfg.task_groups[r.task_id] = sim::find_task(task_name(r.task_id)).skill;
        } catch (const std::exception&) {
          throw std::invalid_argument("evaluate: --hold-out skills needs the benchmark's task names; task '" +
                                      task_name(r.task_id) + "' of the rollouts is not a task of any suite");
        }
      }
  } else if (cfg.hold_out != "tasks") {
    throw std::invalid_argument("evaluate: hold_out must be 'tasks' or 'skills', got '" + cfg.hold_out + "'");
  }
  p.splits = make_splits(full, split_cfg);
  const auto& splits = p.splits;

  out["protocol"] = {{"n_splits", cfg.splits.n_splits},
                     {"n_unseen", cfg.splits.n_unseen},
                     {"hold_out", cfg.hold_out},
                     {"train_fraction", cfg.splits.train_fraction},
                     {"selection_fraction", cfg.splits.selection_fraction},
                     {"seed", cfg.splits.seed},
                     {"budget", cfg.budget},
                     {"guard_budget", cfg.guard_budget},
                     {"guard_max_epochs", cfg.guard_train.max_epochs},
                     {"optimizer_steps", cfg.optimizer_steps},
                     {"budget_rule", cfg.optimizer_steps > 0
                                         ? "every learned method (SAFE-MLP/LSTM, LogpZO, FIPER, GUARD): the same configurations "
                                           "and at most optimizer_steps optimiser steps per configuration (fewer where a method "
                                           "stops early)"
                                         : "each method's own epochs (no common optimiser-step cap)"},
                     {"alphas", cfg.alphas},
                     {"overrides", cfg.overrides},
                     {"variant_seeds", cfg.variant_seeds},
                     {"bootstrap", cfg.bootstrap},
                     {"chance_draws", cfg.chance_draws},
                     {"horizon", cfg.horizon == Horizon::kTaskMin ? "task_min" : "episode"},
                     {"metric", cfg.within_task ? "within_task_auc" : "roc_auc"},
                     {"threads_per_job", cfg.threads},
                     {"jobs", cfg.jobs},
                     {"selection", std::string(cfg.within_task ? "within-task ROC-AUC" : "pooled ROC-AUC") +
                                       " on the selection episodes; thresholds and GUARD's band calibrated on the selection "
                                       "successes; reported on seen-test and unseen, never used to choose"}};
  for (const auto& sp : splits) {
    json unseen_names = json::array();
    for (int t : sp.unseen_tasks) unseen_names.push_back(task_name(t));
    out["splits"].push_back({{"index", sp.index},
                             {"seen_tasks", sp.seen_tasks},
                             {"unseen_tasks", sp.unseen_tasks},
                             {"unseen_task_names", unseen_names},
                             {"n_train", sp.train.size()},
                             {"n_selection", sp.selection.size()},
                             {"n_seen_test", sp.seen_test.size()},
                             {"n_unseen", sp.unseen.size()}});
  }
  return p;
}

// ---- GUARD's variant refits ----------------------------------------------------

std::string default_kv_variant(const RolloutDataset& data) {
  return data.default_variant.empty() ? "kv_top_10" : data.default_variant;
}

// One variant refit of GUARD: which stream it reads, and where c_t and b_t sit in it.
struct VariantSpec {
  std::string key, stream, label;
  FeatureLayout layout;
};

// Every variant the report's tables need, each once, in the order they are computed: Table 2's
// KV variants, the saliency targets (with the default KV row), leave-one-feature-out (with the
// default KV row when Table 2 does not compute it).
std::vector<VariantSpec> variant_specs(const RolloutDataset& data, const EvalConfig& cfg) {
  std::vector<VariantSpec> out;
  std::set<std::string> seen;
  auto add = [&](const std::string& key, const std::string& stream, const FeatureLayout& layout, const std::string& label) {
    if (seen.insert(key).second) out.push_back({key, stream, label, layout});
  };
  const std::string kv_default = default_kv_variant(data);
  if (cfg.table2)
    for (const auto& var : data.variants)
      if (var.rfind("kv_", 0) == 0) add(var, variant_stream(var), FeatureLayout{}, "table 2: " + var);
  if (cfg.embedding_target) {
    bool any = false;
    for (const auto& var : data.variants)
      if (var.rfind("emb_", 0) == 0) {
        add(var, variant_stream(var), FeatureLayout{}, "saliency target: " + var);
        any = true;
      }
    if (any) add(kv_default, variant_stream(kv_default), FeatureLayout{}, "saliency target: " + kv_default);
  }
  if (cfg.leave_one_out) {
    if (!cfg.table2) add(kv_default, variant_stream(kv_default), FeatureLayout{}, "leave one out: baseline " + kv_default);
    for (int f = 0; f < static_cast<int>(kGuardFeatureNames.size()); ++f) {
      FeatureLayout layout;
      auto shift = [f](int idx) { return idx == f ? -1 : (idx > f ? idx - 1 : idx); };
      layout.calibration_index = shift(kGuardFeatureC);
      layout.lse_index = shift(kGuardFeatureB);
      add(std::string("-") + kGuardFeatureNames[f], drop_feature_stream(f), layout,
          std::string("leave one out: -") + kGuardFeatureNames[f]);
    }
  }
  return out;
}

// One variant on one split: its seeds' refits of the split's chosen configuration.
struct VariantSplit {
  json run;
  double unseen_mean = kNaN;
};

VariantSplit variant_split(const EvalConfig& cfg, const Prepared& p, const baselines::GuardScorerConfig& chosen,
                           const VariantSpec& spec, const TaskSplit& sp) {
  const auto& full = p.v.full;
  const auto& view = p.v.view;
  json run;
  std::vector<double> seen_aucs, unseen_aucs;
  for (int seed = 0; seed < cfg.variant_seeds; ++seed) {
    auto gc = chosen;
    gc.stream = spec.stream;
    gc.layout = spec.layout;
    gc.train.targets.lse_index = spec.layout.lse_index;  // b_t from the stream, or from the default stream's flags
    gc.train.seed += static_cast<std::uint64_t>(seed);
    try {
      baselines::GuardScorer s(gc);
      s.fit(full, sp.train);
      const Aucs a = aucs_of(s, view, sp.seen_test), b = aucs_of(s, view, sp.unseen);
      seen_aucs.push_back(cfg.within_task ? a.within : a.pooled);
      unseen_aucs.push_back(cfg.within_task ? b.within : b.pooled);
    } catch (const std::exception& e) {
      run["error"] = e.what();
    }
  }
  auto mean = [](const std::vector<double>& xs) {
    double s = 0;
    int n = 0;
    for (double x : xs)
      if (std::isfinite(x)) { s += x; ++n; }
    return n ? s / n : kNaN;
  };
  const char* metric = cfg.within_task ? "within_task_auc" : "roc_auc";
  run["seen"] = {{metric, num(mean(seen_aucs))}};
  run["unseen"] = {{metric, num(mean(unseen_aucs))}};
  json per_seed = json::array();
  for (std::size_t i = 0; i < unseen_aucs.size(); ++i) per_seed.push_back({{"seen", num(seen_aucs[i])}, {"unseen", num(unseen_aucs[i])}});
  run["per_seed"] = per_seed;
  return {run, mean(unseen_aucs)};
}

// Some consecutive configurations [first, first + count) of one method's search on one split:
// each configuration's fit and selection ROC-AUC, and the best of them calibrated and evaluated
// (its share of the split's run). A split's blocks combine into its run exactly as one search
// over all its configurations would (combine_blocks), so the search can be spread over processes.
struct BlockOutcome {
  json search = json::array();
  bool has_best = false;
  double best_auc = -1;
  json run = json::object();  // config, calibration_error, seen, unseen, whole_episode, alphas, alpha_sweep
  ScoredEpisodes seen, unseen;
  std::vector<ScoreRow> rows;
  bool has_chosen = false;
  baselines::GuardScorerConfig chosen;
  double seconds = 0;
};

BlockOutcome run_block(const RolloutDataset& data, const EvalConfig& cfg, const Prepared& p, const std::string& method,
                       const TaskSplit& sp, std::size_t first, std::size_t count, bool with_rows) {
  const auto t0 = std::chrono::steady_clock::now();
  const auto& full = p.v.full;
  const auto& view = p.v.view;
  BlockOutcome o;
  json& run = o.run;
  std::unique_ptr<FailureScorer> best;
  const auto cands = candidates_for(method, cfg, data.n_action_steps);
  const std::size_t end = std::min(cands.size(), first + std::min(count, cands.size()));
  for (std::size_t k = first; k < end; ++k) {
    const auto& c = cands[k];
    std::unique_ptr<FailureScorer> s;
    double auc = kNaN;
    std::string error;
    try {
      s = c.make();
      s->fit(full, sp.train);
      const Aucs sel = aucs_of(*s, view, sp.selection);
      auc = cfg.within_task ? sel.within : sel.pooled;
    } catch (const std::exception& e) {
      error = e.what();
    }
    o.search.push_back({{"config", c.description},
                        {"selection_auc", num(auc)},
                        {"optimizer_steps", s ? s->optimizer_steps() : 0},
                        {"error", error}});
    // a method that cannot rank (constant scores: auc 0.5) is still reported
    if (s && (std::isfinite(auc) ? auc : 0.0) > o.best_auc) {
      o.best_auc = std::isfinite(auc) ? auc : 0.0;
      best = std::move(s);
    }
  }
  o.has_best = best != nullptr;
  if (best) {
    run["config"] = best->config();
    try {
      best->calibrate(view, sp.selection);
    } catch (const std::exception& e) {
      run["calibration_error"] = e.what();
    }
    const auto seen = evaluate_part(*best, view, sp.seen_test);
    const auto unseen = evaluate_part(*best, view, sp.unseen);
    run["seen"] = part_json(seen);
    run["unseen"] = part_json(unseen);
    o.unseen = unseen.scored;
    o.seen = seen.scored;
    if (cfg.whole_episode_table && cfg.horizon == Horizon::kTaskMin)
      run["whole_episode"] = {{"seen", aucs_of(*best, full, sp.seen_test).to_json()},
                              {"unseen", aucs_of(*best, full, sp.unseen).to_json()}};
    if (with_rows) {
      // train and selection are scored here; seen-test and unseen reuse the scores reported above
      const struct {
        const char* role;
        const std::vector<std::size_t>* idx;
        const std::vector<double>* scores;
      } roles[] = {{"train", &sp.train, nullptr},
                   {"selection", &sp.selection, nullptr},
                   {"seen-test", &sp.seen_test, &seen.scored.scores},
                   {"unseen", &sp.unseen, &unseen.scored.scores}};
      for (const auto& part : roles)
        for (std::size_t k = 0; k < part.idx->size(); ++k) {
          const std::size_t i = (*part.idx)[k];
          const auto& r = view.rollouts[i];
          double q = kNaN;
          if (part.scores) {
            q = (*part.scores)[k];
          } else {
            try {
              q = best->episode_score(r);
            } catch (const std::exception&) {
            }
          }
          o.rows.push_back({method, sp.index, p.v.file_index[i], r.id, r.task_id, r.failed, part.role, q});
        }
    }
    if (method == "guard") {
      auto* g = dynamic_cast<baselines::GuardScorer*>(best.get());
      if (g) {
        o.chosen = g->settings();
        o.has_chosen = true;
      }
      if (g && g->detector()) {
        const auto& band = g->detector()->band();
        for (double a : cfg.alphas)
          // The band's order statistic: with n calibration curves every alpha below
          // 1/(n+1) picks the largest score, so neighbouring alphas can alarm alike.
          run["alphas"][alpha_key(a)] = {{"seen", guard_at_alpha(*g, view, sp.seen_test, a)},
                                         {"unseen", guard_at_alpha(*g, view, sp.unseen, a)},
                                         {"band", {{"n_calibration", band.n()},
                                                   {"k_alpha", band.k_alpha(a)},
                                                   {"lambda", num(band.lambda(a))}}}};
        for (double a : cfg.alpha_sweep)
          run["alpha_sweep"][alpha_key(a)] = {{"seen", guard_at_alpha(*g, view, sp.seen_test, a)},
                                              {"unseen", guard_at_alpha(*g, view, sp.unseen, a)}};
      }
    }
  }
  o.seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  return o;
}

// One split of one method: the search over every configuration, the best one's run.
struct SplitOutcome {
  json run;
  ScoredEpisodes seen, unseen;
  std::vector<ScoreRow> rows;
  baselines::GuardScorerConfig chosen;
  std::string log;  // the progress line
};

// The blocks of one split (in configuration order) as one search: the configurations' entries
// in order, the first configuration of greatest selection ROC-AUC as the best, time summed.
SplitOutcome combine_blocks(const std::vector<const BlockOutcome*>& blocks, const EvalConfig& cfg,
                            const std::string& method, int split) {
  SplitOutcome o;
  json search = json::array();
  double seconds = 0, best_auc = -1;
  const BlockOutcome* best = nullptr;
  for (const auto* b : blocks) {
    for (const auto& e : b->search) search.push_back(e);
    seconds += b->seconds;
    if (b->has_best && b->best_auc > best_auc) {
      best_auc = b->best_auc;
      best = b;
    }
  }
  if (!best) {
    o.run = {{"search", search}, {"error", "every configuration failed"}};
    o.log = method + " split " + std::to_string(split) + ": every configuration failed";
    return o;
  }
  o.run = best->run;
  o.run["search"] = search;
  o.run["seconds"] = seconds;
  o.seen = best->seen;
  o.unseen = best->unseen;
  o.rows = best->rows;
  if (best->has_chosen) o.chosen = best->chosen;
  const json& run = o.run;
  const char* metric = cfg.within_task ? "within_task_auc" : "roc_auc";
  char line[256];
  std::snprintf(line, sizeof line, "%s split %d: %s seen-test %.3f, unseen %.3f (%zu configs, %.1f s)", method.c_str(),
                split, metric, run["seen"][metric].is_number() ? run["seen"][metric].get<double>() : kNaN,
                run["unseen"][metric].is_number() ? run["unseen"][metric].get<double>() : kNaN, search.size(), seconds);
  o.log = line;
  return o;
}

// A block outcome as JSON and back, bit for bit: doubles print as their shortest round-trip
// text and NaN as null.
json doubles_json(const std::vector<double>& xs) {
  json a = json::array();
  for (double x : xs) a.push_back(num(x));
  return a;
}
std::vector<double> doubles_from(const json& a) {
  std::vector<double> xs;
  for (const auto& x : a) xs.push_back(x.is_number() ? x.get<double>() : kNaN);
  return xs;
}
json scored_json(const ScoredEpisodes& s) {
  return {{"scores", doubles_json(s.scores)}, {"labels", s.labels}, {"tasks", s.tasks}};
}
ScoredEpisodes scored_from(const json& j) {
  ScoredEpisodes s;
  s.scores = doubles_from(j.at("scores"));
  s.labels = j.at("labels").get<std::vector<int>>();
  s.tasks = j.at("tasks").get<std::vector<int>>();
  return s;
}
json rows_json(const std::vector<ScoreRow>& rows) {
  json a = json::array();
  for (const auto& r : rows)
    a.push_back({r.method, r.split, r.episode, r.id, r.task_id, r.failed, r.role, num(r.score)});
  return a;
}
std::vector<ScoreRow> rows_from(const json& a) {
  std::vector<ScoreRow> rows;
  for (const auto& r : a)
    rows.push_back({r.at(0).get<std::string>(), r.at(1).get<int>(), r.at(2).get<std::size_t>(), r.at(3).get<std::string>(),
                    r.at(4).get<int>(), r.at(5).get<bool>(), r.at(6).get<std::string>(),
                    r.at(7).is_number() ? r.at(7).get<double>() : kNaN});
  return rows;
}
json block_json(const BlockOutcome& b) {
  json j = {{"search", b.search}, {"has_best", b.has_best}, {"best_auc", b.best_auc}, {"run", b.run},
            {"seen", scored_json(b.seen)}, {"unseen", scored_json(b.unseen)}, {"rows", rows_json(b.rows)},
            {"seconds", b.seconds}};
  if (b.has_chosen) j["chosen"] = baselines::to_json(b.chosen);
  return j;
}
BlockOutcome block_from(const json& j) {
  BlockOutcome b;
  b.search = j.at("search");
  b.has_best = j.at("has_best").get<bool>();
  b.best_auc = j.at("best_auc").get<double>();
  b.run = j.at("run");
  b.seen = scored_from(j.at("seen"));
  b.unseen = scored_from(j.at("unseen"));
  b.rows = rows_from(j.at("rows"));
  b.seconds = j.at("seconds").get<double>();
  if (j.contains("chosen")) {
    b.chosen = baselines::guard_config_from_json(j["chosen"], {});
    b.has_chosen = true;
  }
  return b;
}

// The search's units: (method, split, block of configs_per_unit configurations; 0 = a whole
// search per unit), in that order.
std::vector<SearchUnit> units_of(const RolloutDataset& data, const EvalConfig& cfg, const Prepared& p,
                                 std::size_t configs_per_unit) {
  std::vector<SearchUnit> units;
  for (const auto& method : p.methods) {
    const std::size_t n = std::max<std::size_t>(1, candidates_for(method, cfg, data.n_action_steps).size());
    const std::size_t per = configs_per_unit == 0 ? n : configs_per_unit;
    for (const auto& sp : p.splits)
      for (std::size_t first = 0; first < n; first += per) units.push_back({method, sp.index, first, per});
  }
  return units;
}

// What every partial of one evaluation must agree on: results.json's header (the data's
// summary, horizons, protocol and splits, without the thread counts, which change no number),
// the methods and the units.
json unit_settings(const Prepared& p, std::size_t configs_per_unit, std::size_t n_units) {
  json s = p.header;
  s["protocol"].erase("jobs");
  s["protocol"].erase("threads_per_job");
  s["methods"] = p.methods;
  s["configs_per_unit"] = configs_per_unit;
  s["n_units"] = n_units;
  return s;
}

}  // namespace

json part_metrics(const FailureScorer& s, const RolloutSet& set, const std::vector<std::size_t>& idx) {
  return part_json(evaluate_part(s, set, idx));
}

std::vector<baselines::GuardScorerConfig> guard_search_configs(const EvalConfig& cfg) {
  SearchConfig sc;
  sc.budget = cfg.guard_budget;
  sc.seed = cfg.splits.seed;
  sc.base = cfg.guard_train;
  if (cfg.optimizer_steps > 0) sc.base.max_steps = cfg.optimizer_steps;
  std::vector<baselines::GuardScorerConfig> out;
  for (auto i : search_indices(cfg.guard_space, sc))
    out.push_back(guard_config_of(search_trial(cfg.guard_space, i, sc), baselines::streams::kGuard));
  return out;
}

std::vector<TaskHorizon> task_horizons(const RolloutSet& set) {
  std::map<int, TaskHorizon> m;
  for (const auto& r : set.rollouts) {
    auto [it, fresh] = m.try_emplace(r.task_id);
    TaskHorizon& h = it->second;
    h.task_id = r.task_id;
    h.cut = fresh ? r.length() : std::min(h.cut, r.length());
    h.first_alarm_step = std::max(h.first_alarm_step, first_alarm_step(r));
    ++h.episodes;
  }
  std::vector<TaskHorizon> out;
  for (auto& [t, h] : m) {
    h.monitored = h.cut > h.first_alarm_step ? h.cut - h.first_alarm_step : 0;
    out.push_back(h);
  }
  return out;
}

std::vector<std::string> EvalConfig::problems() const {
  std::vector<std::string> out;
  auto known = baselines::scorer_methods();
  for (const auto& m : baselines::reference_methods()) known.push_back(m);
  for (const auto& m : methods)
    if (std::find(known.begin(), known.end(), m) == known.end()) out.push_back("evaluate: unknown method '" + m + "'");
  for (double a : alphas)
    if (!(a > 0 && a < 1)) out.push_back("evaluate: alpha " + std::to_string(a) + " outside (0, 1)");
  for (double a : alpha_sweep)
    if (!(a > 0 && a < 1)) out.push_back("evaluate: alpha_sweep value " + std::to_string(a) + " outside (0, 1)");
  if (budget < 1 || guard_budget < 1) out.push_back("evaluate: budgets must be >= 1");
  if (optimizer_steps < 0) out.push_back("evaluate: optimizer_steps must be >= 0 (0: no cap)");
  if (variant_seeds < 1) out.push_back("evaluate: variant_seeds must be >= 1");
  if (bootstrap < 0) out.push_back("evaluate: bootstrap must be >= 0");
  if (min_monitored < 1) out.push_back("evaluate: min_monitored must be >= 1");
  for (const auto& p : guard_space.problems()) out.push_back("evaluate: guard search space: " + p);
  return out;
}

void EvalConfig::use_quick_budget() {
  optimizer_steps = kQuickOptimizerSteps;
  guard_train.max_epochs = 60;  // GUARD's published cap: the optimiser-step cap binds first
  overrides = {{"safe_lstm", {{"epochs", 100}}}, {"safe_mlp", {{"epochs", 100}}}, {"logpzo", {{"epochs", 50}}},
               {"fiper", {{"max_epochs", 30}, {"target_hidden", {256, 256}}, {"predictor_hidden", {256, 256, 256}}, {"rnd_out", 64}}}};
}

void write_scores_jsonl(const std::string& path, const std::vector<ScoreRow>& rows) {
  std::ofstream f(path);
  if (!f) throw std::runtime_error(path + ": cannot write");
  for (const auto& r : rows)
    f << json{{"method", r.method}, {"split", r.split}, {"episode", r.episode}, {"id", r.id}, {"task_id", r.task_id},
              {"failed", r.failed}, {"role", r.role}, {"score", num(r.score)}}
             .dump()
      << "\n";
  f.close();
  if (!f) throw std::runtime_error(path + ": write failed");
}

json premise_statistics(const RolloutDataset& data, int n_resamples, std::uint64_t seed) {
  const std::string top = variant_stream("kv_top_10"), rnd = variant_stream("kv_random_10"),
                    least = variant_stream("kv_least_10");
  json out = json::object();
  if (data.set.rollouts.empty() || !data.set.rollouts.front().has(top) || !data.set.rollouts.front().has(rnd) ||
      !data.set.rollouts.front().has(least))
    return out;
  // group -> per-episode values
  struct Group {
    std::vector<std::vector<double>> s_top, s_rnd, s_least, ordered, entropy, log_n, entropy_share;
  };
  // ln N is known when every rollout has its attended positions (N >= 2: ln 1 = 0 bounds nothing)
  const bool with_n = data.attended_positions.size() == data.set.rollouts.size() &&
                      std::all_of(data.attended_positions.begin(), data.attended_positions.end(), [](int n) { return n >= 2; });
  std::map<std::string, Group> groups;
  for (std::size_t i = 0; i < data.set.rollouts.size(); ++i) {
    const auto& r = data.set.rollouts[i];
    const auto& a = r.stream(top);
    const auto& b = r.stream(rnd);
    const auto& c = r.stream(least);
    const double ln_n = with_n ? std::log(static_cast<double>(data.attended_positions[i])) : kNaN;
    std::vector<double> vt, vr, vl, vo, ve, vn, vs;
    for (std::size_t t = 0; t < r.length(); ++t) {
      const double e = a.step(t)[kGuardFeatureE];  // the same for every variant (the original cache's attention)
      if (with_n && std::isfinite(e)) {
        ve.push_back(e);
        vn.push_back(ln_n);
        vs.push_back(e / ln_n);
      }
      const double st = a.step(t)[kGuardFeatureS], sr = b.step(t)[kGuardFeatureS], sl = c.step(t)[kGuardFeatureS];
      if (!std::isfinite(st) || !std::isfinite(sr) || !std::isfinite(sl)) continue;
      vt.push_back(st);
      vr.push_back(sr);
      vl.push_back(sl);
      vo.push_back(st > sr && sr > sl ? 1.0 : 0.0);
    }
    const std::string task = task_name_of(data, r.task_id);
    for (const std::string& key : {std::string("all"), std::string(r.failed ? "all/failure" : "all/success"),
                                   task + (r.failed ? "/failure" : "/success")}) {
      auto& g = groups[key];
      g.s_top.push_back(vt);
      g.s_rnd.push_back(vr);
      g.s_least.push_back(vl);
      g.ordered.push_back(vo);
      g.entropy.push_back(ve);
      g.log_n.push_back(vn);
      g.entropy_share.push_back(vs);
    }
  }
  std::uint64_t k = 0;
  for (auto& [key, g] : groups) {
    std::size_t steps = 0;
    for (const auto& v : g.ordered) steps += v.size();
    out[key] = {{"episodes", g.ordered.size()},
                {"chunk_steps", steps},
                {"mean_S_top", interval_json(pooled_mean_interval(g.s_top, n_resamples, seed + 4 * k))},
                {"mean_S_random", interval_json(pooled_mean_interval(g.s_rnd, n_resamples, seed + 4 * k + 1))},
                {"mean_S_least", interval_json(pooled_mean_interval(g.s_least, n_resamples, seed + 4 * k + 2))},
                {"share_top_gt_random_gt_least", interval_json(pooled_mean_interval(g.ordered, n_resamples, seed + 4 * k + 3))}};
    if (with_n) {  // seeds apart from the S statistics' (4 per group), so those are unchanged
      const std::uint64_t s2 = seed + 4 * groups.size() + 3 * k;
      out[key]["mean_E"] = interval_json(pooled_mean_interval(g.entropy, n_resamples, s2));
      out[key]["mean_ln_N"] = interval_json(pooled_mean_interval(g.log_n, n_resamples, s2 + 1));
      out[key]["mean_E_over_ln_N"] = interval_json(pooled_mean_interval(g.entropy_share, n_resamples, s2 + 2));
    }
    ++k;
  }
  return out;
}

std::vector<double> chance_split_means(const RolloutSet& set, const std::vector<std::vector<std::size_t>>& parts,
                                       int n_draws, bool within) {
  // labels and tasks do not change between draws: gather them once per split
  std::vector<std::vector<int>> y(parts.size()), task(parts.size());
  for (std::size_t s = 0; s < parts.size(); ++s)
    for (auto i : parts[s]) {
      y[s].push_back(set.rollouts.at(i).failed ? 1 : 0);
      task[s].push_back(set.rollouts[i].task_id);
    }
  std::vector<double> out;
  out.reserve(static_cast<std::size_t>(std::max(n_draws, 0)));
  for (int d = 0; d < n_draws; ++d) {
    double sum = 0;
    int n = 0;
    for (std::size_t s = 0; s < parts.size(); ++s) {
      std::vector<double> q;
      for (auto i : parts[s]) q.push_back(baselines::chance_uniform(set.rollouts[i].id, static_cast<std::uint64_t>(d)));
      const double a = auc_or_nan(q, y[s], task[s], within);
      if (std::isfinite(a)) {
        sum += a;
        ++n;
      }
    }
    out.push_back(n > 0 ? sum / n : kNaN);
  }
  return out;
}

namespace {

struct RestoreThreads {  // the fits set libtorch's intra-op threads (cfg.threads); restored on return
  int before = at::get_num_threads();
  ~RestoreThreads() { at::set_num_threads(before); }
};

void check_config(const EvalConfig& cfg) {
  const auto problems = cfg.problems();
  if (!problems.empty()) throw std::invalid_argument(problems.front());
}

// "method safe, split 2, configurations 3-5"
std::string unit_text(const SearchUnit& u) {
  return "method " + u.method + ", split " + std::to_string(u.split) + ", configurations " + std::to_string(u.first) +
         "-" + std::to_string(u.first + u.count - 1);
}

// The partials' blocks by (method, split), checked against the evaluation they claim to be of.
std::map<std::pair<std::string, int>, std::vector<BlockOutcome>> read_partials(const RolloutDataset& data,
                                                                               const EvalConfig& cfg, const Prepared& p,
                                                                               const std::vector<SearchPartial>& partials) {
  if (partials.empty()) throw std::invalid_argument("evaluate: no partial results given");
  auto where = [](const SearchPartial& s) { return s.source.empty() ? std::string("a partial result") : s.source; };
  auto field = [&](const SearchPartial& s, const char* key) -> const json& {
    if (!s.result.is_object() || !s.result.contains(key))
      throw std::invalid_argument(where(s) + ": field " + key + ": missing (expected a partial result of guard evaluate --unit)");
    return s.result[key];
  };
  const json& first_settings = field(partials.front(), "settings");
  const std::size_t per = first_settings.value("configs_per_unit", std::size_t{0});
  const auto units = units_of(data, cfg, p, per);
  const json expected = unit_settings(p, per, units.size());
  std::vector<const SearchPartial*> by_unit(units.size(), nullptr);
  for (const auto& s : partials) {
    const json& settings = field(s, "settings");
    if (settings != expected) {
      const json patch = json::diff(expected, settings);
      const std::string at = patch.empty() ? std::string("?") : patch[0].value("path", std::string("?"));
      throw std::invalid_argument(where(s) + ": settings differ from this evaluation's at " + at +
                                  " (a partial of another run, rollout file or flags)");
    }
    const std::size_t k = field(s, "unit").get<std::size_t>();
    if (k >= units.size())
      throw std::invalid_argument(where(s) + ": field unit: " + std::to_string(k) + " (expected < " +
                                  std::to_string(units.size()) + ")");
    if (by_unit[k] && by_unit[k]->result != s.result)
      throw std::invalid_argument(where(s) + ": unit " + std::to_string(k) + " is also in " + where(*by_unit[k]) +
                                  " with other results");
    by_unit[k] = &s;
  }
  std::string missing;
  std::size_t n_missing = 0;
  for (std::size_t k = 0; k < units.size(); ++k)
    if (!by_unit[k]) {
      if (n_missing++ < 8) missing += (missing.empty() ? "" : "; ") + std::to_string(k) + " (" + unit_text(units[k]) + ")";
    }
  if (n_missing)
    throw std::invalid_argument("evaluate: " + std::to_string(n_missing) + " of " + std::to_string(units.size()) +
                                " search units missing: " + missing + (n_missing > 8 ? "; ..." : ""));
  std::map<std::pair<std::string, int>, std::vector<BlockOutcome>> blocks;
  for (std::size_t k = 0; k < units.size(); ++k) {
    try {
      blocks[{units[k].method, units[k].split}].push_back(block_from(field(*by_unit[k], "outcome")));
    } catch (const json::exception& e) {
      throw std::invalid_argument(where(*by_unit[k]) + ": field outcome: malformed (" + e.what() + ")");
    }
  }
  return blocks;  // units are in (method, split, block) order: each vector is in configuration order
}

// The variant units' results, checked against the search partials' settings; all of them.
std::map<std::size_t, VariantSplit> read_variant_partials(const RolloutDataset& data, const EvalConfig& cfg,
                                                          const Prepared& p, const SearchPartial& a_search,
                                                          const std::vector<SearchPartial>& variants) {
  const bool have_guard = std::find(p.methods.begin(), p.methods.end(), "guard") != p.methods.end();
  const auto specs = have_guard ? variant_specs(data, cfg) : std::vector<VariantSpec>{};
  const std::size_t n = specs.size() * p.splits.size();
  auto where = [](const SearchPartial& s) { return s.source.empty() ? std::string("a partial result") : s.source; };
  std::map<std::size_t, VariantSplit> out;
  for (const auto& v : variants) {
    if (v.result.value("settings", json()) != a_search.result.at("settings"))
      throw std::invalid_argument(where(v) + ": settings differ from the search units' (" + where(a_search) +
                                  "): a variant unit of another run");
    const auto k = v.result.at("variant_unit").get<std::size_t>();
    if (k >= n)
      throw std::invalid_argument(where(v) + ": field variant_unit: " + std::to_string(k) + " (expected < " +
                                  std::to_string(n) + ")");
    if (v.result.value("key", std::string()) != specs[k / p.splits.size()].key)
      throw std::invalid_argument(where(v) + ": field key: " + v.result.value("key", std::string()) + " (expected " +
                                  specs[k / p.splits.size()].key + ")");
    const json& m = v.result.at("unseen_mean");
    out[k] = {v.result.at("run"), m.is_number() ? m.get<double>() : kNaN};
  }
  std::string missing;
  std::size_t n_missing = 0;
  for (std::size_t k = 0; k < n; ++k)
    if (!out.count(k) && n_missing++ < 8)
      missing += (missing.empty() ? "" : "; ") + std::to_string(k) + " (" + specs[k / p.splits.size()].label + ", split " +
                 std::to_string(p.splits[k % p.splits.size()].index) + ")";
  if (n_missing)
    throw std::invalid_argument("evaluate: " + std::to_string(n_missing) + " of " + std::to_string(n) +
                                " variant units missing: " + missing + (n_missing > 8 ? "; ..." : ""));
  return out;
}

json run_protocol_impl(const RolloutDataset& data, const EvalConfig& cfg, std::vector<ScoreRow>* score_rows,
                       const std::vector<SearchPartial>* partials);

}  // namespace

std::vector<SearchUnit> search_units(const RolloutDataset& data, const EvalConfig& cfg, std::size_t configs_per_unit) {
  check_config(cfg);
  return units_of(data, cfg, prepare(data, cfg), configs_per_unit);
}

json run_search_unit(const RolloutDataset& data, const EvalConfig& cfg, std::size_t configs_per_unit, std::size_t unit) {
  check_config(cfg);
  RestoreThreads restore_threads;
  const Prepared p = prepare(data, cfg);
  const auto units = units_of(data, cfg, p, configs_per_unit);
  if (unit >= units.size())
    throw std::invalid_argument("evaluate: --unit " + std::to_string(unit) + ": expected < " +
                                std::to_string(units.size()) + " (the search units of these settings)");
  const SearchUnit& u = units[unit];
  BlockOutcome b;
  parallel_splits(1, 1, cfg.threads, [&](std::size_t) {
    b = run_block(data, cfg, p, u.method, p.splits[static_cast<std::size_t>(u.split)], u.first, u.count, true);
  });
  char took[32];
  std::snprintf(took, sizeof took, "%.1f s", b.seconds);
  say(cfg, "unit " + std::to_string(unit) + " of " + std::to_string(units.size()) + " (" + unit_text(u) + "): " +
               std::to_string(b.search.size()) + " configurations in " + took);
  return {{"settings", unit_settings(p, configs_per_unit, units.size())},
          {"unit", unit},
          {"method", u.method},
          {"split", u.split},
          {"first", u.first},
          {"count", u.count},
          {"outcome", block_json(b)}};
}

std::size_t variant_unit_count(const RolloutDataset& data, const EvalConfig& cfg) {
  check_config(cfg);
  const Prepared p = prepare(data, cfg);
  const bool have_guard = std::find(p.methods.begin(), p.methods.end(), "guard") != p.methods.end();
  return have_guard ? variant_specs(data, cfg).size() * p.splits.size() : 0;
}

json run_variant_unit(const RolloutDataset& data, const EvalConfig& cfg, const std::vector<SearchPartial>& search,
                      std::size_t unit) {
  check_config(cfg);
  RestoreThreads restore_threads;
  const Prepared p = prepare(data, cfg);
  const bool have_guard = std::find(p.methods.begin(), p.methods.end(), "guard") != p.methods.end();
  const auto specs = have_guard ? variant_specs(data, cfg) : std::vector<VariantSpec>{};
  const std::size_t n = specs.size() * p.splits.size();
  if (unit >= n)
    throw std::invalid_argument("evaluate: --variant-unit " + std::to_string(unit) + ": expected < " + std::to_string(n) +
                                " (the variant units of these settings)");
  std::vector<SearchPartial> search_only;
  for (const auto& s : search)
    if (!s.result.contains("variant_unit")) search_only.push_back(s);
  const auto blocks = read_partials(data, cfg, p, search_only);
  const std::size_t si = unit % p.splits.size();
  const auto& spec = specs[unit / p.splits.size()];
  std::vector<const BlockOutcome*> guard_blocks;
  for (const auto& b : blocks.at({"guard", p.splits[si].index})) guard_blocks.push_back(&b);
  const auto chosen = combine_blocks(guard_blocks, cfg, "guard", p.splits[si].index).chosen;
  VariantSplit r;
  const auto t0 = std::chrono::steady_clock::now();
  parallel_splits(1, 1, cfg.threads, [&](std::size_t) { r = variant_split(cfg, p, chosen, spec, p.splits[si]); });
  char took[32];
  std::snprintf(took, sizeof took, "%.1f s", std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count());
  say(cfg, "variant unit " + std::to_string(unit) + " of " + std::to_string(n) + " (" + spec.label + ", split " +
               std::to_string(p.splits[si].index) + "): " + took);
  return {{"settings", search_only.front().result.at("settings")},
          {"variant_unit", unit},
          {"key", spec.key},
          {"split", p.splits[si].index},
          {"run", r.run},
          {"unseen_mean", num(r.unseen_mean)}};
}

json run_protocol(const RolloutDataset& data, const EvalConfig& cfg, std::vector<ScoreRow>* score_rows) {
  return run_protocol_impl(data, cfg, score_rows, nullptr);
}

json run_protocol(const RolloutDataset& data, const EvalConfig& cfg, std::vector<ScoreRow>* score_rows,
                  const std::vector<SearchPartial>& partials) {
  return run_protocol_impl(data, cfg, score_rows, &partials);
}

namespace {

json run_protocol_impl(const RolloutDataset& data, const EvalConfig& cfg, std::vector<ScoreRow>* score_rows,
                       const std::vector<SearchPartial>* partials) {
  check_config(cfg);
  RestoreThreads restore_threads;
  const Prepared p = prepare(data, cfg);
  const auto& methods = p.methods;
  json out = p.header;
  const auto& view = p.v.view;
  const auto& splits = p.splits;
  std::map<std::pair<std::string, int>, std::vector<BlockOutcome>> given;
  std::map<std::size_t, VariantSplit> given_variants;  // variant unit -> its result
  if (partials) {
    std::vector<SearchPartial> search, variants;
    for (const auto& s : *partials) (s.result.contains("variant_unit") ? variants : search).push_back(s);
    given = read_partials(data, cfg, p, search);
    if (!variants.empty()) given_variants = read_variant_partials(data, cfg, p, search.front(), variants);
  }
  std::mutex log_mutex;

  // per method and split: the reported episodes' scores (for the paired differences)
  std::map<std::string, std::vector<ScoredEpisodes>> unseen_scores, seen_scores;
  std::vector<baselines::GuardScorerConfig> guard_chosen(splits.size());
  const int jobs = std::max(1, std::min<int>(cfg.jobs, static_cast<int>(splits.size())));  // splits side by side
  for (const auto& method : methods) {
    const auto t_method = std::chrono::steady_clock::now();
    std::vector<SplitOutcome> outcomes(splits.size());
    const int threads = cfg.threads;  // per fit, whatever the jobs: the numbers never depend on --eval-jobs
    auto one_split = [&](std::size_t i) {
      std::vector<const BlockOutcome*> blocks;
      BlockOutcome here;
      if (partials) {
        for (const auto& b : given.at({method, splits[i].index})) blocks.push_back(&b);
      } else {
        here = run_block(data, cfg, p, method, splits[i], 0, std::numeric_limits<std::size_t>::max(), score_rows != nullptr);
        blocks.push_back(&here);
      }
      outcomes[i] = combine_blocks(blocks, cfg, method, splits[i].index);
      std::lock_guard<std::mutex> lock(log_mutex);
      say(cfg, outcomes[i].log);
    };
    if (partials) {
      for (std::size_t i = 0; i < splits.size(); ++i) one_split(i);
    } else {
      parallel_splits(splits.size(), jobs, threads, one_split);
    }
    std::vector<json> runs;
    for (std::size_t i = 0; i < splits.size(); ++i) {
      auto& o = outcomes[i];
      runs.push_back(std::move(o.run));
      unseen_scores[method].push_back(std::move(o.unseen));
      seen_scores[method].push_back(std::move(o.seen));
      if (score_rows) score_rows->insert(score_rows->end(), o.rows.begin(), o.rows.end());
      if (method == "guard") guard_chosen[i] = o.chosen;
    }
    const double seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t_method).count();
    // the search's training budget as spent: optimiser steps over its configurations, per split
    std::vector<std::int64_t> steps;  // per split
    for (const auto& run : runs) {
      steps.push_back(0);
      if (run.contains("search"))
        for (const auto& e : run["search"]) steps.back() += e.value("optimizer_steps", std::int64_t{0});
    }
    json budget = budget_of(method, candidates_for(method, cfg, data.n_action_steps), cfg.optimizer_steps);
    const auto [lo, hi] = std::minmax_element(steps.begin(), steps.end());
    budget["optimizer_steps_per_split"] = {
        {"mean", steps.empty() ? 0.0 : std::accumulate(steps.begin(), steps.end(), 0.0) / static_cast<double>(steps.size())},
        {"min", steps.empty() ? 0 : *lo},
        {"max", steps.empty() ? 0 : *hi}};
    out["methods"][method] = {{"per_split", runs},
                              {"budget", budget},
                              {"seconds", seconds},
                              {"parallel_splits", jobs},
                              {"threads", threads > 0 ? threads : at::get_num_threads()}};
    out["methods"][method].update(aggregate(runs));
  }

  // The chance row as a null distribution: cfg.chance_draws know-nothing scorers on the same
  // reported episodes, and for every method the share of them that reach its mean.
  if (cfg.chance_draws > 0) {
    json cn = {{"draws", cfg.chance_draws},
               {"note", "split-mean ROC-AUC of chance_uniform(id, d), d = 0.." + std::to_string(cfg.chance_draws - 1) +
                            " (d = 0 is the chance row); p = (1 + draws >= the method's mean) / (1 + draws), one-sided"}};
    for (const auto& [part, member] : {std::pair<const char*, std::vector<std::size_t> TaskSplit::*>{"seen", &TaskSplit::seen_test},
                                       {"unseen", &TaskSplit::unseen}}) {
      std::vector<std::vector<std::size_t>> parts;
      for (const auto& sp : splits) parts.push_back(sp.*member);
      for (const bool within : {true, false}) {
        const char* metric = within ? "within_task_auc" : "roc_auc";
        const auto means = chance_split_means(view, parts, cfg.chance_draws, within);
        double m = 0, m2 = 0;
        int n = 0;
        for (double x : means)
          if (std::isfinite(x)) { m += x; m2 += x * x; ++n; }
        const double mean = n ? m / n : kNaN;
        const double sd = n > 1 ? std::sqrt(std::max(0.0, (m2 - n * mean * mean) / (n - 1))) : kNaN;
        const Interval range = percentile_interval(mean, means, 0.95);
        cn[part][metric] = {{"mean", num(mean)}, {"sd", num(sd)}, {"lo", num(range.lo)}, {"hi", num(range.hi)},
                            {"draw_0", num(means.empty() ? kNaN : means[0])}};
        for (const auto& method : methods) {
          const json& mj = out["methods"][method];
          const json* x = mj.contains("mean") && mj["mean"].contains(part) ? &mj["mean"][part] : nullptr;
          if (method == "chance" || !x || !x->contains(metric) || !(*x)[metric].is_number()) continue;
          const double value = (*x)[metric].get<double>();
          // the null over the splits the method's mean is over (where it has a finite value)
          std::vector<std::vector<std::size_t>> own;
          for (std::size_t si = 0; si < splits.size() && mj.contains("per_split"); ++si) {
            const json& run = mj["per_split"][si];
            if (run.contains(part) && run[part].contains(metric) && run[part][metric].is_number()) own.push_back(parts[si]);
          }
          const auto null = own.size() == parts.size() ? means : chance_split_means(view, own, cfg.chance_draws, within);
          std::size_t finite = 0, reach = 0;
          for (double d : null)
            if (std::isfinite(d)) {
              ++finite;
              if (d >= value - 1e-12) ++reach;
            }
          out["methods"][method]["vs_chance"][part][metric] = static_cast<double>(1 + reach) / static_cast<double>(1 + finite);
        }
      }
    }
    out["chance_null"] = cn;
  }

  // Paired differences: GUARD minus each other method, over the same reported episodes.
  const bool have_guard = std::find(methods.begin(), methods.end(), "guard") != methods.end();
  if (have_guard) {
    std::uint64_t k = 0;
    for (const auto& method : methods) {
      if (method == "guard") continue;
      json d;
      for (const auto& [part, table] : {std::pair<const char*, decltype(&unseen_scores)>{"unseen", &unseen_scores},
                                        {"seen", &seen_scores}}) {
        const auto& g = (*table)["guard"];
        const auto& b = (*table)[method];
        // splits where either method has no scores are left out of both
        std::vector<ScoredEpisodes> ga, bb;
        int wins = 0, compared = 0, wins_within = 0, compared_within = 0;
        for (std::size_t s = 0; s < g.size() && s < b.size(); ++s) {
          if (g[s].scores.empty() || b[s].scores.empty()) continue;
          ga.push_back(g[s]);
          bb.push_back(b[s]);
          const double wg = within_task_auc(g[s].scores, g[s].labels, g[s].tasks),
                       wb = within_task_auc(b[s].scores, b[s].labels, b[s].tasks);
          if (std::isfinite(wg) && std::isfinite(wb)) {
            ++compared_within;
            if (wg > wb) ++wins_within;
          }
          const bool two = std::count(g[s].labels.begin(), g[s].labels.end(), 1) > 0 &&
                           std::count(g[s].labels.begin(), g[s].labels.end(), 0) > 0;
          if (!two) continue;
          ++compared;
          if (roc_auc(g[s].scores, g[s].labels) > roc_auc(b[s].scores, b[s].labels)) ++wins;
        }
        d[part] = {{"roc_auc", interval_json(paired_auc_difference(ga, bb, cfg.bootstrap, cfg.bootstrap_seed + 2 * k))},
                   {"within_task_auc",
                    interval_json(paired_auc_difference(ga, bb, cfg.bootstrap, cfg.bootstrap_seed + 2 * k + 1, 0.95, true))},
                   {"guard_wins_splits", wins},
                   {"splits_compared", compared},
                   {"guard_wins_splits_within_task", wins_within},
                   {"splits_compared_within_task", compared_within}};
      }
      out["paired_differences"][method] = d;
      ++k;
    }
    out["paired_differences_note"] =
        "GUARD minus the method: mean over splits of the ROC-AUC difference on the same episodes; 95 % percentile "
        "interval of a paired bootstrap over episodes, stratified by split and outcome";
  }

  // GUARD's variants: each split's chosen configuration (its full settings, so on the default
  // stream the seed-0 refit reproduces Table 1's fit), trained again on another stream with
  // variant_seeds training seeds; per split the mean over seeds. Each (variant, split) is one
  // variant unit: computed here, or read from its partial result (guard evaluate --variant-unit).
  std::map<std::string, std::vector<double>> variant_unseen;  // stream key -> per-split seed-mean unseen AUC
  std::map<std::string, json> variant_json;                   // stream key -> its table row
  const auto specs = have_guard ? variant_specs(data, cfg) : std::vector<VariantSpec>{};
  for (std::size_t vi = 0; vi < specs.size(); ++vi) {
    const auto& spec = specs[vi];
    say(cfg, spec.label);
    std::vector<json> runs(splits.size());
    std::vector<double> unseen_means(splits.size(), kNaN);
    auto one = [&](std::size_t si) {
      const auto k = vi * splits.size() + si;
      const VariantSplit r = given_variants.count(k) ? given_variants.at(k)
                                                     : variant_split(cfg, p, guard_chosen[si], spec, splits[si]);
      runs[si] = r.run;
      unseen_means[si] = r.unseen_mean;
    };
    if (given_variants.empty()) parallel_splits(splits.size(), jobs, cfg.threads, one);
    else for (std::size_t si = 0; si < splits.size(); ++si) one(si);
    variant_unseen[spec.key] = unseen_means;
    json j = {{"per_split", runs}};
    j.update(aggregate(runs));
    j["unseen_interval"] = interval_json(mean_interval(unseen_means, cfg.bootstrap, cfg.bootstrap_seed + 17));
    variant_json[spec.key] = j;
  }
  const std::string kv_default = default_kv_variant(data);
  auto add_differences = [&](json& table) {
    if (!variant_unseen.count(kv_default)) return;
    const auto& base = variant_unseen[kv_default];
    for (auto it = table.begin(); it != table.end(); ++it) {
      const auto key = it.key();
      std::string vkey = key;
      if (!variant_unseen.count(vkey)) vkey = "-" + key;  // leave-one-out rows
      if (!variant_unseen.count(vkey) || vkey == kv_default) continue;
      std::vector<double> diff;
      const auto& x = variant_unseen[vkey];
      for (std::size_t s = 0; s < x.size() && s < base.size(); ++s) diff.push_back(x[s] - base[s]);
      (*it)["unseen_minus_default"] = interval_json(mean_interval(diff, cfg.bootstrap, cfg.bootstrap_seed + 29));
    }
  };
  if (have_guard && cfg.table2) {
    for (const auto& var : data.variants)
      if (var.rfind("kv_", 0) == 0) out["table2"][var] = variant_json.at(var);
    add_differences(out["table2"]);
  }
  if (have_guard && cfg.embedding_target) {
    for (const auto& var : data.variants)
      if (var.rfind("emb_", 0) == 0) out["saliency_target"][var] = variant_json.at(var);
    // The KV-cache row is the same refit as Table 2's default row.
    if (out.contains("saliency_target")) {
      out["saliency_target"][kv_default] = variant_json.at(kv_default);
      add_differences(out["saliency_target"]);
    }
  }
  if (have_guard && cfg.leave_one_out) {
    for (const auto* name : kGuardFeatureNames) out["leave_one_out"][name] = variant_json.at(std::string("-") + name);
    add_differences(out["leave_one_out"]);
  }
  out["premise"] = premise_statistics(data, cfg.bootstrap > 0 ? std::min(cfg.bootstrap, 1000) : 0, cfg.bootstrap_seed + 41);
  return out;
}

}  // namespace

}  // namespace guard::eval
