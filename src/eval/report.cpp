#include "guard/eval/report.h"

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <map>
#include <functional>
#include <sstream>
#include <stdexcept>

namespace guard::eval {

namespace {

using nlohmann::json;

// Value at a JSON pointer, or NaN.
double at(const json& j, const std::string& ptr) {
  const json::json_pointer p(ptr);
  if (!j.contains(p) || !j[p].is_number()) return std::nan("");
  return j[p].get<double>();
}

std::string pct(double x) {
  if (!std::isfinite(x)) return "—";
  char b[32];
  std::snprintf(b, sizeof b, "%.2f", 100.0 * x);
  return b;
}

std::string pct_sd(double m, double s) {
  if (!std::isfinite(m)) return "—";
  std::string out = pct(m);
  if (std::isfinite(s)) out += " ± " + pct(s);
  return out;
}

// Marks the best (bold) and second best (underlined) of a column.
std::vector<std::string> mark(const std::vector<double>& v, const std::vector<std::string>& text) {
  std::vector<std::size_t> order;
  for (std::size_t i = 0; i < v.size(); ++i)
    if (std::isfinite(v[i])) order.push_back(i);
  std::sort(order.begin(), order.end(), [&](auto a, auto b) { return v[a] > v[b]; });
  std::vector<std::string> out = text;
  if (!order.empty()) out[order[0]] = "**" + text[order[0]] + "**";
  if (order.size() > 1) out[order[1]] = "<u>" + text[order[1]] + "</u>";
  return out;
}

std::vector<std::string> method_order(const json& results) {
  static const std::vector<std::string> paper = {"chance", "length", "safe_lstm", "safe_mlp", "knn_euclidean",
                                                 "knn_cosine", "mahalanobis", "pca_kmeans", "logpzo", "fiper",
                                                 "stac", "stac_single", "guard"};
  std::vector<std::string> out;
  if (!results.contains("methods")) return out;
  for (const auto& m : paper)
    if (results["methods"].contains(m)) out.push_back(m);
  for (auto it = results["methods"].begin(); it != results["methods"].end(); ++it)
    if (std::find(out.begin(), out.end(), it.key()) == out.end()) out.push_back(it.key());
  return out;
}

bool is_reference(const std::string& m) { return m == "chance" || m == "length"; }

// The headline metric's key ("within_task_auc" or "roc_auc").
std::string metric_of(const json& r) {
  return r.contains("protocol") ? r["protocol"].value("metric", std::string("roc_auc")) : std::string("roc_auc");
}

// "+1.23 [-0.50, 2.90]" in points from an interval object.
std::string diff_text(const json& d) {
  if (!d.is_object() || !d.contains("estimate") || !d["estimate"].is_number()) return "—";
  char b[96];
  const double e = d["estimate"].get<double>() * 100;
  if (d["lo"].is_number() && d["hi"].is_number())
    std::snprintf(b, sizeof b, "%+.1f [%+.1f, %+.1f]", e, d["lo"].get<double>() * 100, d["hi"].get<double>() * 100);
  else
    std::snprintf(b, sizeof b, "%+.1f", e);
  return b;
}

// "48.2 [45.0, 51.3]" in percent from an interval object.
std::string interval_text(const json& d) {
  if (!d.is_object() || !d.contains("estimate") || !d["estimate"].is_number()) return "—";
  char b[96];
  if (d["lo"].is_number() && d["hi"].is_number())
    std::snprintf(b, sizeof b, "%.1f [%.1f, %.1f]", 100 * d["estimate"].get<double>(), 100 * d["lo"].get<double>(),
                  100 * d["hi"].get<double>());
  else
    std::snprintf(b, sizeof b, "%.1f", 100 * d["estimate"].get<double>());
  return b;
}

// "49.9 [37.9, 61.6]": the chance null's mean and 95 % range of one part and metric (in percent).
std::string null_range_text(const json& r, const std::string& part, const std::string& metric) {
  const auto p = "/chance_null/" + part + "/" + metric;
  if (!std::isfinite(at(r, p + "/mean"))) return "—";
  char b[96];
  std::snprintf(b, sizeof b, "%.1f [%.1f, %.1f]", 100 * at(r, p + "/mean"), 100 * at(r, p + "/lo"), 100 * at(r, p + "/hi"));
  return b;
}

}  // namespace

std::string method_display_name(const std::string& m) {
  static const std::map<std::string, std::string> names = {
      {"safe_lstm", "SAFE-LSTM"}, {"safe_mlp", "SAFE-MLP"},     {"knn_euclidean", "Euclidean k-NN"},
      {"knn_cosine", "Cosine k-NN"}, {"mahalanobis", "Mahalanobis"}, {"pca_kmeans", "PCA-KMeans"},
      {"logpzo", "LogpZO"},       {"fiper", "FIPER"},          {"stac", "STAC"},
      {"stac_single", "STAC-single"}, {"guard", "GUARD"}, {"chance", "Chance"}, {"length", "Length (steps so far)"}};
  auto it = names.find(m);
  return it == names.end() ? m : it->second;
}

std::string render_table1_by_policy(const std::vector<std::pair<std::string, json>>& blocks) {
  if (blocks.empty()) throw std::invalid_argument("render_table1_by_policy: no results");
  for (const auto& [label, r] : blocks)
    if (!r.is_object() || !r.contains("methods"))
      throw std::invalid_argument(label + ": field methods: missing (expected results.json of guard evaluate or guard demo)");
  const std::string key = metric_of(blocks.front().second);
  for (const auto& [label, r] : blocks)
    if (metric_of(r) != key)
      throw std::invalid_argument(label + ": headline metric " + metric_of(r) + ", the first block's is " + key);
  // methods: the first block's order, then any the others add
  std::vector<std::string> methods;
  for (const auto& b : blocks)
    for (const auto& m : method_order(b.second))
      if (std::find(methods.begin(), methods.end(), m) == methods.end()) methods.push_back(m);
  // columns: per block seen, unseen, average
  std::vector<std::vector<std::string>> cols;
  for (const auto& [label, r] : blocks) {
    std::vector<double> seen, unseen, avg;
    std::vector<std::string> ts, tu, ta;
    for (const auto& m : methods) {
      const bool has = r["methods"].contains(m);
      const json j = has ? r["methods"][m] : json::object();
      const double s = has ? at(j, "/mean/seen/" + key) : std::nan(""), u = has ? at(j, "/mean/unseen/" + key) : std::nan("");
      const bool ref = is_reference(m);
      seen.push_back(ref ? std::nan("") : s);
      unseen.push_back(ref ? std::nan("") : u);
      avg.push_back(!ref && std::isfinite(s) && std::isfinite(u) ? (s + u) / 2 : std::nan(""));
      // the chance row: its null distribution's mean and 95 % range where computed (as Table 1)
      const bool null_row = m == "chance" && r.contains("chance_null");
      ts.push_back(null_row ? null_range_text(r, "seen", key) : pct_sd(s, has ? at(j, "/std/seen/" + key) : std::nan("")));
      tu.push_back(null_row ? null_range_text(r, "unseen", key) : pct_sd(u, has ? at(j, "/std/unseen/" + key) : std::nan("")));
      const double ns = null_row ? at(r, "/chance_null/seen/" + key + "/mean") : s,
                   nu = null_row ? at(r, "/chance_null/unseen/" + key + "/mean") : u;
      ta.push_back(pct(std::isfinite(ns) && std::isfinite(nu) ? (ns + nu) / 2 : std::nan("")));
    }
    cols.push_back(mark(seen, ts));
    cols.push_back(mark(unseen, tu));
    cols.push_back(mark(avg, ta));
  }
  const std::string label = key == "within_task_auc" ? "within-task ROC-AUC" : "ROC-AUC";
  std::ostringstream os;
  os << "| Method |";
  for (const auto& b : blocks) os << " " << b.first << ": seen | " << b.first << ": unseen | " << b.first << ": average |";
  os << "\n|---|";
  for (std::size_t i = 0; i < blocks.size(); ++i) os << "---|---|---|";
  os << "\n";
  for (std::size_t i = 0; i < methods.size(); ++i) {
    std::string name = method_display_name(methods[i]);
    if (is_reference(methods[i])) name = "*" + name + "* (reference)";
    os << "| " << name << " |";
    for (const auto& c : cols) os << " " << c[i] << " |";
    os << "\n";
  }
  os << "\n" << label << " (%), mean ± standard deviation over each block's task-held-out splits (the chance "
     << "row: the mean and 95 % range of its know-nothing null where computed); **best**, <u>second best</u> per "
     << "column among the detectors (the reference rows are not ranked).\n\n";
  for (const auto& [name, r] : blocks) {
    const json d = r.value("dataset", json::object());
    os << "- **" << name << "**: policy " << d.value("policy", std::string("(not recorded)")) << ", "
       << d.value("episodes", 0) << " episodes, success " << pct(d.value("success_rate", std::nan(""))) << " %, "
       << r.value("splits", json::array()).size() << " splits";
    // GUARD's unseen lead over the best other detector (by unseen mean), with its paired interval
    std::string best;
    double best_u = -1;
    for (const auto& m : method_order(r)) {
      if (m == "guard" || is_reference(m)) continue;
      const double u = at(r["methods"][m], "/mean/unseen/" + key);
      if (std::isfinite(u) && u > best_u) best_u = u, best = m;
    }
    const json pd = r.value("paired_differences", json::object());
    if (!best.empty() && pd.contains(best))
      os << "; GUARD − " << method_display_name(best) << " (best other detector, unseen): "
         << diff_text(pd[best]["unseen"][key]) << " points";
    os << "\n";
  }
  return os.str();
}

std::string render_table1(const json& r) {
  const auto methods = method_order(r);
  const std::string key = metric_of(r);
  const bool within = key == "within_task_auc";
  std::vector<double> seen, unseen, avg;
  std::vector<std::string> ts, tu, ta;
  for (const auto& m : methods) {
    const auto& j = r["methods"][m];
    const double s = at(j, "/mean/seen/" + key), u = at(j, "/mean/unseen/" + key);
    const bool ref = is_reference(m);  // reference rows are not ranked
    seen.push_back(ref ? std::nan("") : s);
    unseen.push_back(ref ? std::nan("") : u);
    avg.push_back(!ref && std::isfinite(s) && std::isfinite(u) ? (s + u) / 2 : std::nan(""));
    // the chance row: the mean and 95 % range of its null distribution, where computed
    const bool null_row = m == "chance" && r.contains("chance_null");
    ts.push_back(null_row ? null_range_text(r, "seen", key) : pct_sd(s, at(j, "/std/seen/" + key)));
    tu.push_back(null_row ? null_range_text(r, "unseen", key) : pct_sd(u, at(j, "/std/unseen/" + key)));
    const double ns = null_row ? at(r, "/chance_null/seen/" + key + "/mean") : s,
                 nu = null_row ? at(r, "/chance_null/unseen/" + key + "/mean") : u;
    ta.push_back(pct(std::isfinite(ns) && std::isfinite(nu) ? (ns + nu) / 2 : std::nan("")));
  }
  ts = mark(seen, ts);
  tu = mark(unseen, tu);
  ta = mark(avg, ta);
  const std::string other = within ? "roc_auc" : "within_task_auc";
  const std::string label = within ? "within-task ROC-AUC" : "ROC-AUC";
  const std::string other_label = within ? "pooled ROC-AUC" : "within-task ROC-AUC";
  std::ostringstream os;
  os << "| Method | Seen-test " << label << " (%) | Unseen " << label << " (%) | Average | Unseen " << other_label
     << " (%) | p vs chance, unseen | GUARD − method, unseen (points, 95 % CI) | Splits GUARD wins (unseen) |\n"
        "|---|---|---|---|---|---|---|---|\n";
  const json pd = r.value("paired_differences", json::object());
  for (std::size_t i = 0; i < methods.size(); ++i) {
    const auto& m = methods[i];
    const auto& j = r["methods"][m];
    std::string name = method_display_name(m);
    if (is_reference(m)) name = "*" + name + "* (reference)";
    std::string d = "—", w = "—";
    if (pd.contains(m)) {
      d = diff_text(pd[m]["unseen"][key]);
      const std::string suffix = within ? "_within_task" : "";
      w = std::to_string(pd[m]["unseen"].value("guard_wins_splits" + suffix, 0)) + " / " +
          std::to_string(pd[m]["unseen"].value("splits_compared" + suffix, 0));
    }
    const double pv = at(j, "/vs_chance/unseen/" + key);
    const double draws = r.contains("chance_null") ? r["chance_null"].value("draws", 0) : 0;
    char pbuf[48] = "—";
    if (std::isfinite(pv) && draws > 0 && pv <= 1.0 / (draws + 1) + 1e-12)
      std::snprintf(pbuf, sizeof pbuf, "≤ %.2g (no draw reached it)", 1.0 / (draws + 1));
    else if (std::isfinite(pv))
      std::snprintf(pbuf, sizeof pbuf, "%.3f", pv);
    const std::string pooled = m == "chance" && r.contains("chance_null")
                                   ? null_range_text(r, "unseen", other)
                                   : pct_sd(at(j, "/mean/unseen/" + other), at(j, "/std/unseen/" + other));
    os << "| " << name << " | " << ts[i] << " | " << tu[i] << " | " << ta[i] << " | " << pooled << " | " << pbuf << " | " << d
       << " | " << w << " |\n";
  }
  os << "\nMean ± standard deviation over " << r.value("splits", json::array()).size()
     << " task-held-out splits; **best**, <u>second best</u> per column among the detectors (the reference rows are "
        "not ranked). Seen-test episodes were used for nothing but this table; unseen tasks were never seen in "
        "training or selection. ";
  if (within)
    os << "Within-task ROC-AUC counts only (failure, success) pairs of the same task: each task is scored on its own "
          "horizon, and the tasks differ in horizon and success rate, so a pooled ROC-AUC lets the horizon alone rank "
          "episodes (see the length row in the pooled column); within a task every episode is scored on the same steps "
          "and the length row is exactly 50. ";
  if (r.contains("chance_null"))
    os << "The chance row is the null distribution of a score that knows nothing (one uniform draw per episode, the "
          "same in every split): the mean and 95 % range of Table 1's split mean over "
       << r["chance_null"].value("draws", 0)
       << " draws on the same episodes. p vs chance is the share of those draws that reach the method's unseen mean "
          "(one-sided, (1 + k) / (1 + draws)). ";
  os << "The difference column is GUARD minus the method on the same unseen episodes, with a paired bootstrap "
        "interval over episodes (stratified by split and outcome); against the chance row it is its first draw.\n";
  return os.str();
}

std::string render_online_summary(const json& r) {
  std::ostringstream os;
  os << "| Method | Threshold | Split | TPR (%) | TNR (%) | Balanced acc. within tasks (%) | Balanced acc. pooled (%) | "
        "Detection time (%) |\n|---|---|---|---|---|---|---|---|\n";
  for (const auto& m : method_order(r)) {
    const auto& j = r["methods"][m];
    if (!j.contains("mean") || !j["mean"].contains("seen") || !j["mean"]["seen"].contains("tpr")) continue;
    auto row = [&](const std::string& thr, const std::string& base) {
      for (const char* part : {"seen", "unseen"}) {
        const std::string p = base + "/" + part;
        os << "| " << method_display_name(m) << " | " << thr << " | " << (std::string(part) == "seen" ? "seen-test" : part) << " | " << pct(at(j, p + "/tpr"))
           << " | " << pct(at(j, p + "/tnr")) << " | " << pct(at(j, p + "/balanced_accuracy_within_task")) << " | "
           << pct(at(j, p + "/balanced_accuracy")) << " | "
           << pct(at(j, p + "/detection_time")) << " |\n";
      }
    };
    if (m == "guard" && j.contains("mean") && j["mean"].contains("alphas")) {
      for (auto it = j["mean"]["alphas"].begin(); it != j["mean"]["alphas"].end(); ++it)
        row("conformal α = " + it.key(), "/mean/alphas/" + it.key());
    } else {
      row("own calibration", "/mean");
    }
  }
  os << "\nEvery method may alarm only from the first chunk step after GUARD's calibration window, on the scored "
        "horizon of the task. Balanced accuracy within tasks is (TPR + TNR) / 2 per task, weighted by the task's "
        "(failure, success) pairs (tasks with one outcome left out): an alarm rule that knows only the task and the time "
        "gives exactly 50 there, while the pooled TPR and TNR mix tasks of different horizons and success rates (the "
        "length row shows how far that moves them). Detection time: first alarm as a share of that horizon, missed "
        "failures count 100 %.\n";
  // GUARD's band per alpha: which calibration score it sits on.
  const json* g = r["methods"].contains("guard") ? &r["methods"]["guard"] : nullptr;
  if (g && g->contains("per_split") && (*g)["per_split"].is_array()) {
    std::ostringstream bands;
    for (std::size_t split = 0; split < (*g)["per_split"].size(); ++split) {
      const auto& run = (*g)["per_split"][split];
      if (!run.contains("alphas")) continue;
      for (auto it = run["alphas"].begin(); it != run["alphas"].end(); ++it) {
        if (!it->contains("band")) continue;
        const auto& b = (*it)["band"];
        bands << " split " << split << " α " << it.key() << ": λ = A(" << b.value("k_alpha", 0)
              << ") of n = " << b.value("n_calibration", 0) << ";";
      }
    }
    if (!bands.str().empty())
      os << "GUARD's band sits on the k-th smallest calibration score A(k), k = min(n, ⌈(n+1)(1-α)⌉):"
         << bands.str() << "\n";
  }
  return os.str();
}

std::string render_overhead(const json& o) {
  // Columns: each timed run of the monitored policy, then the analytic
  // counts at reference dimensions (e.g. the real SmolVLA).
  struct Col {
    std::string name;
    const json* flops;
    const json* run;  // null: FLOPs only
  };
  std::vector<Col> cols;
  if (o.contains("runs") && o["runs"].is_array())
    for (const auto& run : o["runs"])
      if (run.contains("flops"))
        cols.push_back({o.value("policy", std::string("policy")) + ", saliency through " +
                            (run["saliency_steps"].is_string() ? std::string("all steps")
                                                               : "the last " + run["saliency_steps"].dump() + " step(s)"),
                        &run["flops"], &run});
  if (o.contains("reference_flops") && o["reference_flops"].is_object())
    for (auto it = o["reference_flops"].begin(); it != o["reference_flops"].end(); ++it)
      cols.push_back({it.key() + " (analytic)", &it.value(), nullptr});
  if (cols.empty()) return "```json\n" + o.dump(2) + "\n```\n";
  std::ostringstream os;
  os << "| Stage |";
  for (const auto& c : cols) os << " " << c.name << " |";
  os << "\n|---|";
  for (std::size_t i = 0; i < cols.size(); ++i) os << "---|";
  os << "\n";
  auto num = [](const json& j, const char* k, double scale, int prec) {
    if (!j.contains(k) || !j[k].is_number()) return std::string("-");
    char b[48];
    std::snprintf(b, sizeof b, "%.*f", prec, j[k].get<double>() * scale);
    return std::string(b);
  };
  auto row = [&](const std::string& label, const std::function<std::string(const Col&)>& cell) {
    os << "| " << label << " |";
    for (const auto& c : cols) os << " " << cell(c) << " |";
    os << "\n";
  };
  row("Vision tower + connector (GFLOPs)", [&](const Col& c) { return num(*c.flops, "vision_gflops", 1, 3); });
  row("VLM prefix (GFLOPs)", [&](const Col& c) { return num(*c.flops, "prefix_gflops", 1, 3); });
  row("Expert step x K (GFLOPs)", [&](const Col& c) {
    return num(*c.flops, "expert_step_gflops", c.flops->value("n_steps", 0.0), 3) + " (K = " +
           std::to_string(c.flops->value("n_steps", 0)) + ")";
  });
  row("GUARD saliency backward (GFLOPs)", [&](const Col& c) { return num(*c.flops, "saliency_backward_gflops", 1, 3); });
  row("GUARD batched probe step (GFLOPs)", [&](const Col& c) { return num(*c.flops, "probe_gflops", 1, 3); });
  row("Generation / with GUARD (GFLOPs)", [&](const Col& c) {
    return num(*c.flops, "generation_tflops", 1e3, 2) + " / " + num(*c.flops, "with_guard_tflops", 1e3, 2);
  });
  row("**FLOP ratio**", [&](const Col& c) { return "**" + num(*c.flops, "flop_ratio", 1, 2) + "x**"; });
  row("Wall clock plain / GUARD (ms)", [&](const Col& c) {
    return c.run ? num(*c.run, "plain_ms", 1, 1) + " / " + num(*c.run, "guard_ms", 1, 1) : std::string("-");
  });
  row("**Wall-clock ratio**", [&](const Col& c) { return c.run ? "**" + num(*c.run, "ratio", 1, 2) + "x**" : std::string("-"); });
  row("max abs(chunk GUARD - chunk plain)", [&](const Col& c) {
    return c.run ? num(*c.run, "chunk_max_abs_diff", 1, 6) : std::string("-");
  });
  os << "\nOne action generation at batch 1 (vision, prefix and K Euler steps); GUARD adds the saliency "
        "backward and one batch-4 counterfactual step. Wall clock: median of "
     << o.value("reps", 0) << " runs, " << o.value("blas", std::string("?")) << " BLAS, " << o.value("threads", 0)
     << " thread(s).\n";
  return os.str();
}

std::string render_settings(const json& r) {
  std::ostringstream os;
  const json p = r.value("protocol", json::object());
  os << "- Episodes: " << r["dataset"].value("episodes", 0) << " monitored rollouts, policy success "
     << pct(at(r, "/dataset/success_rate")) << " %; " << r["dataset"].value("n_action_steps", 0)
     << " actions executed per chunk.\n";
  const bool skills = p.value("hold_out", std::string("tasks")) == "skills";
  os << "- Splits: " << p.value("n_splits", 0) << (skills ? " skill-held-out splits, " : " task-held-out splits, ")
     << p.value("n_unseen", 0)
     << (skills ? " unseen skill(s) each, every task of it held out" : " unseen tasks each")
     << " (listed in results.json); seen tasks' episodes " << pct(p.value("train_fraction", 0.0))
     << " % train / " << pct(p.value("selection_fraction", 0.0)) << " % selection / the rest seen-test, stratified by task and outcome.\n";
  os << "- Selection: " << p.value("selection", std::string()) << ".\n";
  const int step_cap = p.value("optimizer_steps", 0);
  os << "- Search budget: " << p.value("budget", 0) << " configurations per baseline, " << p.value("guard_budget", 0)
     << " for GUARD (fewer where a method's grid is smaller)";
  if (step_cap > 0)
    os << "; every learned method (SAFE-MLP/LSTM, LogpZO, FIPER, GUARD) trains each configuration for at most "
       << step_cap << " optimiser steps, the same for all";
  os << "; epoch caps (GUARD " << p.value("guard_max_epochs", 0) << ", others " << p.value("overrides", json::object()).dump()
     << ")" << (step_cap > 0 ? ", which the step cap reaches first" : "") << "; per method in results.json (methods.*.budget).\n";
  if (r.contains("methods")) {
    std::ostringstream steps;
    for (auto it = r["methods"].begin(); it != r["methods"].end(); ++it) {
      const double s = at(*it, "/budget/optimizer_steps_per_split/mean");
      if (std::isfinite(s) && s > 0)
        steps << (steps.str().empty() ? "" : ", ") << method_display_name(it.key()) << " " << static_cast<long long>(std::llround(s));
    }
    if (!steps.str().empty())
      os << "- Optimiser steps spent per split (all configurations, mean over splits; early stopping ends some "
            "fits sooner): "
         << steps.str() << ". A step costs what each method's batch and network make it cost"
         << (step_cap > 0 ? "; the step cap is the same for every learned method (GUARD and FIPER stop earlier when their validation "
                            "loss stops improving).\n"
                          : "; without a common step cap the methods also differ in how many they get.\n");
  }
  os << "- Horizon: " << (r.contains("horizons") ? r["horizons"].value("rule", std::string()) : std::string("whole episodes")) << ".\n";
  os << "- Variants (Table 2, saliency target, leave-one-out): each split's chosen GUARD configuration refit with "
     << p.value("variant_seeds", 1) << " training seed(s); intervals: bootstrap over splits (" << p.value("bootstrap", 0)
     << " resamples).\n";
  return os.str();
}

std::string render_horizons(const json& r) {
  std::ostringstream os;
  if (!r.contains("horizons")) return "";
  os << "| Task | Cut (chunk steps) | First alarm step | Monitored chunk steps | In the tables |\n|---|---|---|---|---|\n";
  for (auto it = r["horizons"]["per_task"].begin(); it != r["horizons"]["per_task"].end(); ++it)
    os << "| " << it.key() << " | " << (*it)["cut"] << " | " << (*it)["first_alarm_step"] << " | " << (*it)["monitored"]
       << " | " << ((*it).value("included", true) ? "yes" : "no (fewer than " + r["horizons"]["min_monitored"].dump() + ")")
       << " |\n";
  os << "\nCut: the task's shortest episode (SAFE's task_min_step); every episode of the task is scored on chunk "
        "steps before it, so no score can see how long an episode ran. Monitored: the steps after GUARD's calibration "
        "window up to the cut.\n";
  return os.str();
}

std::string render_report(const json& r) {
  std::ostringstream os;
  os << "# GUARD evaluation report\n\n";
  if (r.contains("dataset")) os << "## Settings\n\n" << render_settings(r) << "\n";
  os << "## Table 1: failure-success separability (ROC-AUC)\n\n" << render_table1(r) << "\n";
  if (r.contains("horizons")) os << "## Scored horizon per task\n\n" << render_horizons(r) << "\n";
  os << "## Online failure detection\n\n" << render_online_summary(r) << "\n";

  // the chosen runs scored on whole episodes: what the protocol removes
  bool whole = false;
  for (const auto& m : method_order(r)) whole = whole || (r["methods"][m].contains("mean") && r["methods"][m]["mean"].contains("whole_episode"));
  if (whole) {
    os << "## Secondary: the same runs scored on whole episodes (leaks episode length)\n\n"
          "| Method | Seen-test ROC-AUC (%) | Unseen ROC-AUC (%) | Unseen within-task ROC-AUC (%) |\n|---|---|---|---|\n";
    for (const auto& m : method_order(r)) {
      const auto& j = r["methods"][m];
      os << "| " << method_display_name(m) << " | " << pct_sd(at(j, "/mean/whole_episode/seen/roc_auc"), at(j, "/std/whole_episode/seen/roc_auc"))
         << " | " << pct_sd(at(j, "/mean/whole_episode/unseen/roc_auc"), at(j, "/std/whole_episode/unseen/roc_auc")) << " | "
         << pct_sd(at(j, "/mean/whole_episode/unseen/within_task_auc"), at(j, "/std/whole_episode/unseen/within_task_auc")) << " |\n";
    }
    os << "\nA failure runs to the step limit, a success stops early: on whole episodes the length row alone "
          "separates them, so these numbers are not a comparison of detectors.\n\n";
  }

  auto variant_table = [&](const char* key, const char* title, const char* first_col, const std::string& prefix) {
    if (!r.contains(key)) return;
    const std::string mk = metric_of(r);
    const std::string ml = mk == "within_task_auc" ? "within-task ROC-AUC" : "ROC-AUC";
    os << "## " << title << "\n\n| " << first_col << " | Seen-test " << ml << " (%) | Unseen " << ml
       << " (%) | Unseen, 95 % CI over splits | Unseen − default (points, 95 % CI) |\n|---|---|---|---|---|\n";
    for (auto it = r[key].begin(); it != r[key].end(); ++it)
      os << "| " << prefix << it.key() << " | " << pct_sd(at(*it, "/mean/seen/" + mk), at(*it, "/std/seen/" + mk)) << " | "
         << pct_sd(at(*it, "/mean/unseen/" + mk), at(*it, "/std/unseen/" + mk)) << " | "
         << interval_text(it->value("unseen_interval", json())) << " | " << diff_text(it->value("unseen_minus_default", json()))
         << " |\n";
    os << "\n";
  };
  variant_table("table2", "Table 2: cache-ablation fraction and selection mode", "Variant", "");
  variant_table("leave_one_out", "Leave-one-feature-out", "Removed", "−");
  if (r.contains("leave_one_out"))
    os << "b is the low-sensitivity event (LSE) flag, b_t = 1 when S_t falls below the episode-calibrated threshold "
          "θ_t after the calibration window; the training targets switch to 1 at a failure's first LSE. Without b as "
          "an input the targets still come from b.\n\n";
  variant_table("saliency_target", "Saliency and ablation target: KV cache vs token embeddings", "Target", "");
  if (r.contains("premise") && r["premise"].is_object() && !r["premise"].empty()) {
    const json& first = *r["premise"].begin();
    const bool entropy = first.contains("mean_E");  // files with the attended positions (ln N) known
    os << "## The premise at the probe level (no classifier)\n\n| Group | Episodes | Chunk steps | mean S, top 10 % | "
          "mean S, random 10 % | mean S, least 10 % | share S_top > S_random > S_least (%) |"
       << (entropy ? " mean E | ln N | E / ln N |" : "") << "\n|---|---|---|---|---|---|---|" << (entropy ? "---|---|---|" : "")
       << "\n";
    for (auto it = r["premise"].begin(); it != r["premise"].end(); ++it) {
      auto three = [](const json& d) {
        if (!d.contains("estimate") || !d["estimate"].is_number()) return std::string("—");
        char b[96];
        std::snprintf(b, sizeof b, "%.3f [%.3f, %.3f]", d["estimate"].get<double>(), d.value("lo", 0.0), d.value("hi", 0.0));
        return std::string(b);
      };
      os << "| " << it.key() << " | " << (*it)["episodes"] << " | " << (*it)["chunk_steps"] << " | " << three((*it)["mean_S_top"])
         << " | " << three((*it)["mean_S_random"]) << " | " << three((*it)["mean_S_least"]) << " | "
         << interval_text((*it)["share_top_gt_random_gt_least"]) << " |";
      if (entropy)  // three() shows "—" for a group without the column
        for (const char* k : {"mean_E", "mean_ln_N", "mean_E_over_ln_N"})
          os << " " << three(it->contains(k) ? (*it)[k] : json::object()) << " |";
      os << "\n";
    }
    os << "\nS = ||r+ − r−both|| / ||r+||, the response change when the selected 10 % of visual and language cache "
          "entries are mean-ablated; every variant from the same policy call. Intervals: bootstrap over episodes.";
    if (entropy)
      os << " E is the attention entropy of the expert's last cross-attention layer over the prefix cache (heads "
            "averaged, then queries); ln N, N the positions it attends (padding excluded), is its value for uniform "
            "attention, so E / ln N = 1 means the action head looks everywhere alike.";
    os << "\n\n";
  }
  if (r.contains("methods") && r["methods"].contains("guard") && r["methods"]["guard"].contains("mean") &&
      r["methods"]["guard"]["mean"].contains("alpha_sweep")) {
    os << "## Sensitivity to the conformal level α (GUARD, unseen tasks)\n\n| α | TPR (%) | TNR (%) | Balanced acc. within "
          "tasks (%) | Balanced acc. pooled (%) |\n|---|---|---|---|---|\n";
    const auto& sw = r["methods"]["guard"]["mean"]["alpha_sweep"];
    for (auto it = sw.begin(); it != sw.end(); ++it)
      os << "| α = " << it.key() << " | " << pct(at(*it, "/unseen/tpr")) << " | " << pct(at(*it, "/unseen/tnr")) << " | "
         << pct(at(*it, "/unseen/balanced_accuracy_within_task")) << " | " << pct(at(*it, "/unseen/balanced_accuracy"))
         << " |\n";
    os << "\n";
  }
  if (r.contains("overhead")) os << "## Computational overhead\n\n" << render_overhead(r["overhead"]) << "\n";
  if (r.contains("dataset") && r["dataset"].contains("per_task")) {
    os << "## Policy success per task\n\n| Task | Episodes | Success (%) |\n|---|---|---|\n";
    for (auto it = r["dataset"]["per_task"].begin(); it != r["dataset"]["per_task"].end(); ++it)
      os << "| " << it.key() << " | " << (*it)["episodes"] << " | " << pct(at(*it, "/success_rate")) << " |\n";
    os << "\n";
  }
  if (r.contains("figures") && r["figures"].is_array() && !r["figures"].empty()) {
    os << "## Figures\n\n";
    for (const auto& f : r["figures"]) os << "![" << f.get<std::string>() << "](" << f.get<std::string>() << ")\n\n";
  }
  return os.str();
}

}  // namespace guard::eval
