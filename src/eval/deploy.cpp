// A detector to deploy (see include/guard/eval/deploy.h).
#include "guard/eval/deploy.h"

#include <torch/torch.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <limits>
#include <map>
#include <nlohmann/json.hpp>
#include <random>
#include <set>
#include <sstream>
#include <stdexcept>

#include "guard/baselines/guard_scorer.h"
#include "guard/detect/feature_layout.h"
#include "guard/detect/metrics.h"
#include "guard/eval/statistics.h"

namespace guard::eval {
namespace {

using json = nlohmann::json;
using baselines::RolloutSet;
constexpr double kNaN = std::numeric_limits<double>::quiet_NaN();

json num(double x) { return std::isfinite(x) ? json(x) : json(); }

// The probe settings of the file's default variant, from its run fingerprint.
ProbeConfig probe_of(const json& fp, const std::string& variant, const std::string& where) {
  auto need = [&](const json& j, const char* key) -> const json& {
    if (!j.is_object() || !j.contains(key))
      throw std::runtime_error(where + ": /fingerprint: field " + std::string(key) + ": missing");
    return j.at(key);
  };
  const json& p = need(fp, "probe");
  ProbeConfig c;
  try {
    c.lambda_p = need(p, "lambda_p").get<double>();
    c.gamma = need(p, "gamma").get<double>();
    c.mu = need(p, "mu").get<double>();
    c.calib_start = need(p, "calib_start").get<int>();
    c.calib_end = need(p, "calib_end").get<int>();
    c.eps = need(p, "eps").get<double>();
    c.saliency_steps = need(p, "saliency_steps").get<int>();
    c.seed = need(p, "seed").get<std::uint64_t>();
    c.n_flow_steps = need(fp, "n_flow_steps").get<int>();
    bool found = false;
    for (const auto& v : need(fp, "variants")) {
      if (v.value("name", std::string()) != variant) continue;
      c.rho_vis = c.rho_lang = need(v, "rho").get<double>();
      c.selection = parse_selection_mode(need(v, "selection").get<std::string>());
      if (need(v, "embedding_target").get<bool>())
        throw std::runtime_error(where + ": variant " + variant +
                                 " probes the token embeddings: an online monitor probes the KV cache; use a KV variant");
      found = true;
    }
    if (!found) throw std::runtime_error(where + ": /fingerprint: field variants: no variant named " + variant);
  } catch (const json::exception& e) {
    throw std::runtime_error(where + ": /fingerprint: a probe setting has the wrong type (" + std::string(e.what()) + ")");
  }
  const auto problems = c.problems();
  if (!problems.empty()) throw std::runtime_error(where + ": /fingerprint: " + problems.front());
  return c;
}

struct Parts {
  std::vector<std::size_t> train, selection, held_out;
};

// Every (task, outcome) stratum in seeded random order: round(train n) to train,
// round(selection n) to selection (each at least 1 when n >= 3), the rest held out.
Parts stratified_parts(const RolloutSet& set, double train_fraction, double selection_fraction, std::uint64_t seed) {
  std::map<std::pair<int, bool>, std::vector<std::size_t>> strata;
  for (std::size_t i = 0; i < set.rollouts.size(); ++i)
    strata[{set.rollouts[i].task_id, set.rollouts[i].failed}].push_back(i);
  std::mt19937_64 rng(seed);
  Parts p;
  for (auto& [key, idx] : strata) {
    for (std::size_t i = idx.size(); i > 1; --i) std::swap(idx[i - 1], idx[rng() % i]);
    const std::size_t n = idx.size();
    std::size_t a = static_cast<std::size_t>(std::lround(train_fraction * static_cast<double>(n)));
    std::size_t b = static_cast<std::size_t>(std::lround(selection_fraction * static_cast<double>(n)));
    if (n >= 3) {
      a = std::clamp<std::size_t>(a, 1, n - 2);
      b = std::clamp<std::size_t>(b, 1, n - a - 1);
    } else {
      a = std::min(a, n);
      b = std::min(b, n - a);
    }
    p.train.insert(p.train.end(), idx.begin(), idx.begin() + static_cast<std::ptrdiff_t>(a));
    p.selection.insert(p.selection.end(), idx.begin() + static_cast<std::ptrdiff_t>(a),
                       idx.begin() + static_cast<std::ptrdiff_t>(a + b));
    p.held_out.insert(p.held_out.end(), idx.begin() + static_cast<std::ptrdiff_t>(a + b), idx.end());
  }
  for (auto* v : {&p.train, &p.selection, &p.held_out}) std::sort(v->begin(), v->end());
  return p;
}

// A part's metrics (the protocol's part_metrics) with its count of failures.
json score_part(const baselines::GuardScorer& s, const RolloutSet& set, const std::vector<std::size_t>& idx) {
  json p = part_metrics(s, set, idx);
  p["failures"] = std::count_if(idx.begin(), idx.end(), [&](std::size_t i) { return set.rollouts[i].failed; });
  return p;
}

std::string pct(const json& x) {
  if (!x.is_number()) return "n/a";
  char buf[32];
  std::snprintf(buf, sizeof buf, "%.1f", 100.0 * x.get<double>());
  return buf;
}

std::string model_card_markdown(const json& c) {
  std::ostringstream md;
  md << "# GUARD detector: model card\n\n";
  md << "Fitted by `guard fit-detector` on `" << c["data"]["source"].get<std::string>() << "`.\n\n";
  md << "## Data\n\n";
  md << "- tasks: ";
  bool first = true;
  for (const auto& t : c["data"]["tasks"]) {
    md << (first ? "" : ", ") << t.get<std::string>();
    first = false;
  }
  md << "\n- episodes: " << c["data"]["episodes"] << " (" << c["data"]["failures"] << " failures)\n";
  const std::string grip = c["data"].value("gripper", std::string());
  md << "- policy: `" << c["data"]["policy"].get<std::string>() << "`, " << c["data"]["n_action_steps"]
     << " actions per chunk, " << (grip.empty() ? std::string("grip mode not recorded") : grip + " grip") << "\n";
  md << "- probe variant: `" << c["data"]["variant"].get<std::string>() << "`\n";
  if (!c["data"]["left_out_tasks"].empty()) md << "- left out (monitored for too few chunk steps): " << c["data"]["left_out_tasks"].dump() << "\n";
  md << "\n## Split (per task and outcome, seed " << c["split"]["seed"] << ")\n\n";
  md << "| part | episodes | use |\n|---|---|---|\n";
  md << "| train | " << c["split"]["train"] << " | fits every candidate |\n";
  md << "| selection | " << c["split"]["selection"]
     << " | chooses the candidate (within-task ROC-AUC), calibrates the band on its successes |\n";
  md << "| held-out | " << c["split"]["held_out"] << " | reported here only |\n\n";
  md << "## Search\n\n" << c["search"].size() << " configurations; chosen: `" << c["chosen"]["config"].dump() << "`\n\n";
  md << "| configuration | selection AUC (within task) |\n|---|---|\n";
  for (const auto& t : c["search"])
    md << "| " << t["model"].get<std::string>() << " | " << pct(t["selection_auc"]) << " |\n";
  md << "\n## Held-out scores (task-min horizon, alarms at alpha " << c["alpha"] << ")\n\n";
  md << "| part | n | failures | ROC-AUC | within-task AUC | TPR | TNR | within-task BA | detection time |\n";
  md << "|---|---|---|---|---|---|---|---|---|\n";
  for (const char* part : {"selection", "held_out"}) {
    const auto& p = c["scores"][part];
    md << "| " << part << " | " << p["n"] << " | " << p["failures"] << " | " << pct(p["roc_auc"]) << " | "
       << pct(p["within_task_auc"]) << " | " << pct(p["tpr"]) << " | " << pct(p["tnr"]) << " | "
       << pct(p["balanced_accuracy_within_task"]) << " | " << pct(p["detection_time"]) << " |\n";
  }
  md << "\nChance is 50 on every AUC and balanced accuracy. The selection row was used to choose and calibrate; "
        "only the held-out row estimates what the detector reaches on new episodes of these tasks, and nothing "
        "here says how it does on other tasks (see `guard evaluate`'s unseen-task numbers).\n";
  return md.str();
}

}  // namespace

DeployResult fit_deployable_detector(const RolloutDataset& data, const EvalConfig& cfg, const DeployOptions& opt) {
  const std::string where = opt.source.empty() ? std::string("rollouts") : opt.source;
  if (data.fingerprint.empty())
    throw std::runtime_error(where + ": /fingerprint: missing (a file of format version 1): the probe settings its "
                             "streams were recorded with are unknown, so no monitor could reproduce them; collect again");
  if (!(opt.alpha > 0 && opt.alpha < 1))
    throw std::invalid_argument("fit-detector: alpha " + std::to_string(opt.alpha) + " outside (0, 1)");
  json fp;
  try {
    fp = json::parse(data.fingerprint);
  } catch (const json::exception& e) {
    throw std::runtime_error(where + ": /fingerprint: not valid JSON (" + std::string(e.what()) + ")");
  }
  const ProbeConfig probe = probe_of(fp, data.default_variant, where);

  // the tasks: named ones (each must be in the file) or all; too short ones are left out
  std::map<std::string, int> id_of;
  for (std::size_t id = 0; id < data.task_names.size(); ++id)
    if (!data.task_names[id].empty()) id_of[data.task_names[id]] = static_cast<int>(id);
  std::set<int> wanted;
  for (const auto& t : opt.tasks) {
    const auto it = id_of.find(t);
    if (it == id_of.end()) {
      std::string known;
      for (const auto& [name, id] : id_of) known += (known.empty() ? "" : ", ") + name;
      throw std::invalid_argument("fit-detector: task '" + t + "' is not in " + where + " (it has " + known + ")");
    }
    wanted.insert(it->second);
  }
  RolloutSet all;
  for (const auto& r : data.set.rollouts)
    if (wanted.empty() || wanted.count(r.task_id)) all.rollouts.push_back(r);
  std::map<int, std::size_t> cut;
  json left_out = json::array(), used = json::array();
  std::set<int> keep;
  for (const auto& h : task_horizons(all)) {
    const std::string name = static_cast<std::size_t>(h.task_id) < data.task_names.size() ? data.task_names[static_cast<std::size_t>(h.task_id)]
                                                                                         : std::to_string(h.task_id);
    if (static_cast<int>(h.monitored) < cfg.min_monitored) {
      left_out.push_back(name);
      continue;
    }
    keep.insert(h.task_id);
    used.push_back(name);
    cut[h.task_id] = h.cut;
  }
  RolloutSet full, view;
  for (const auto& r : all.rollouts) {
    if (!keep.count(r.task_id)) continue;
    full.rollouts.push_back(r);
    view.rollouts.push_back(cfg.horizon == Horizon::kTaskMin ? r.prefix(cut[r.task_id]) : r);
  }
  if (full.rollouts.empty())
    throw std::invalid_argument("fit-detector: no task of " + where + " is monitored for " + std::to_string(cfg.min_monitored) +
                                " chunk steps or more");
  const Parts parts = stratified_parts(full, cfg.splits.train_fraction, cfg.splits.selection_fraction, cfg.splits.seed);
  auto both = [&](const std::vector<std::size_t>& idx, const char* part) {
    std::size_t f = 0;
    for (auto i : idx) f += full.rollouts[i].failed ? 1 : 0;
    if (f == 0 || f == idx.size())
      throw std::invalid_argument("fit-detector: the " + std::string(part) + " part (" + std::to_string(idx.size()) +
                                  " episodes) lacks " + (f == 0 ? "failures" : "successes") +
                                  ": collect more episodes or fit on more tasks");
  };
  both(parts.train, "train");
  both(parts.selection, "selection");

  // search: every candidate fitted on train, chosen by selection AUC
  struct RestoreThreads {
    int before = at::get_num_threads();
    ~RestoreThreads() { at::set_num_threads(before); }
  } restore;
  if (cfg.threads > 0) at::set_num_threads(cfg.threads);
  std::unique_ptr<baselines::GuardScorer> best;
  double best_auc = -1;
  json search = json::array();
  for (auto gc : guard_search_configs(cfg)) {
    gc.alpha = opt.alpha;
    auto s = std::make_unique<baselines::GuardScorer>(gc);
    double auc = kNaN;
    std::string error;
    try {
      s->fit(full, parts.train);
      std::vector<double> q;
      std::vector<int> y, task;
      for (auto i : parts.selection) {
        q.push_back(s->episode_score(view.rollouts[i]));
        y.push_back(view.rollouts[i].failed ? 1 : 0);
        task.push_back(view.rollouts[i].task_id);
      }
      auc = cfg.within_task ? within_task_auc(q, y, task) : roc_auc(q, y);
    } catch (const std::exception& e) {
      error = e.what();
    }
    const json c = baselines::to_json(gc);
    char model[160];
    std::snprintf(model, sizeof model, "%s, hidden %d, layers %d, dropout %.2g, lr %.2g, window (%d, %d)",
                  to_string(gc.model.type).c_str(), gc.model.hidden, gc.model.layers, gc.model.dropout, gc.train.lr,
                  gc.train.window.length, gc.train.window.per_episode);
    search.push_back({{"config", c}, {"model", std::string(model)}, {"selection_auc", num(auc)}, {"error", error}});
    if (cfg.log) cfg.log("fit-detector: configuration " + std::to_string(search.size()) + ": selection AUC " + pct(num(auc)));
    if (error.empty() && (std::isfinite(auc) ? auc : 0.0) > best_auc) {
      best_auc = std::isfinite(auc) ? auc : 0.0;
      best = std::move(s);
    }
  }
  if (!best)
    throw std::runtime_error(search.empty() ? std::string("fit-detector: the search has no configuration (guard budget 0?)")
                                            : "fit-detector: every configuration failed (first error: " +
                                                  search.front()["error"].get<std::string>() + ")");
  best->calibrate(view, parts.selection);

  json card = {
      {"format", "guard-model-card"},
      {"data",
       {{"source", where},
        {"tasks", used},
        {"left_out_tasks", left_out},
        {"episodes", full.rollouts.size()},
        {"failures", std::count_if(full.rollouts.begin(), full.rollouts.end(), [](const auto& r) { return r.failed; })},
        {"policy", fp.value("policy", std::string("unidentified"))},
        {"n_action_steps", fp.value("n_action_steps", 0)},
        {"gripper", fp.value("gripper", std::string())},
        {"variant", data.default_variant},
        {"fingerprint", fp}}},
      {"split",
       {{"seed", cfg.splits.seed},
        {"train_fraction", cfg.splits.train_fraction},
        {"selection_fraction", cfg.splits.selection_fraction},
        {"train", parts.train.size()},
        {"selection", parts.selection.size()},
        {"held_out", parts.held_out.size()}}},
      {"horizon", cfg.horizon == Horizon::kTaskMin ? "task_min" : "episode"},
      {"alpha", opt.alpha},
      {"search", search},
      {"chosen", {{"config", best->config()}, {"selection_auc", num(best_auc)}}},
      {"scores",
       {{"selection", score_part(*best, view, parts.selection)},
        {"held_out", parts.held_out.empty()
                         ? json{{"n", 0}, {"failures", 0}, {"roc_auc", nullptr}, {"within_task_auc", nullptr},
                                {"tpr", nullptr}, {"tnr", nullptr}, {"balanced_accuracy", nullptr},
                                {"balanced_accuracy_within_task", nullptr}, {"detection_time", nullptr}}
                         : score_part(*best, view, parts.held_out)}}}};

  DeployResult out;
  const std::string policy = fp.value("policy", std::string());
  out.bundle = std::make_unique<DetectorBundle>(DetectorBundle{*best->detector(), probe, policy == "unidentified" ? "" : policy,
                                                               fp.value("n_action_steps", 0), card.dump(), std::string(),
                                                               fp.value("gripper", std::string())});
  out.card_json = card.dump(2);
  out.model_card = model_card_markdown(card);
  return out;
}

}  // namespace guard::eval
