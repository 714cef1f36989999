#include "guard/eval/report.h"

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <map>
#include <functional>
#include <sstream>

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
  static const std::vector<std::string> paper = {"safe_lstm", "safe_mlp", "knn_euclidean", "knn_cosine",
                                                 "mahalanobis", "pca_kmeans", "logpzo", "fiper",
                                                 "stac", "stac_single", "guard"};
  std::vector<std::string> out;
  if (!results.contains("methods")) return out;
  for (const auto& m : paper)
    if (results["methods"].contains(m)) out.push_back(m);
  for (auto it = results["methods"].begin(); it != results["methods"].end(); ++it)
    if (std::find(out.begin(), out.end(), it.key()) == out.end()) out.push_back(it.key());
  return out;
}

}  // namespace

std::string method_display_name(const std::string& m) {
  static const std::map<std::string, std::string> names = {
      {"safe_lstm", "SAFE-LSTM"}, {"safe_mlp", "SAFE-MLP"},     {"knn_euclidean", "Euclidean k-NN"},
      {"knn_cosine", "Cosine k-NN"}, {"mahalanobis", "Mahalanobis"}, {"pca_kmeans", "PCA-KMeans"},
      {"logpzo", "LogpZO"},       {"fiper", "FIPER"},          {"stac", "STAC"},
      {"stac_single", "STAC-single"}, {"guard", "GUARD"}};
  auto it = names.find(m);
  return it == names.end() ? m : it->second;
}

std::string render_table1(const json& r) {
  const auto methods = method_order(r);
  std::vector<double> seen, unseen, avg;
  std::vector<std::string> ts, tu, ta;
  for (const auto& m : methods) {
    const auto& j = r["methods"][m];
    const double s = at(j, "/mean/seen/roc_auc"), u = at(j, "/mean/unseen/roc_auc");
    seen.push_back(s);
    unseen.push_back(u);
    avg.push_back(std::isfinite(s) && std::isfinite(u) ? (s + u) / 2 : std::nan(""));
    ts.push_back(pct_sd(s, at(j, "/std/seen/roc_auc")));
    tu.push_back(pct_sd(u, at(j, "/std/unseen/roc_auc")));
    ta.push_back(pct(avg.back()));
  }
  ts = mark(seen, ts);
  tu = mark(unseen, tu);
  ta = mark(avg, ta);
  std::ostringstream os;
  os << "| Method | Seen ROC-AUC (%) | Unseen ROC-AUC (%) | Average |\n|---|---|---|---|\n";
  for (std::size_t i = 0; i < methods.size(); ++i)
    os << "| " << method_display_name(methods[i]) << " | " << ts[i] << " | " << tu[i] << " | " << ta[i] << " |\n";
  os << "\nMean ± standard deviation over " << r.value("splits", json::array()).size()
     << " task-held-out splits; **best**, <u>second best</u> per column.\n";
  return os.str();
}

std::string render_online_summary(const json& r) {
  std::ostringstream os;
  os << "| Method | Threshold | Split | TPR (%) | TNR (%) | Balanced acc. (%) | Detection time (%) |\n"
        "|---|---|---|---|---|---|---|\n";
  for (const auto& m : method_order(r)) {
    const auto& j = r["methods"][m];
    auto row = [&](const std::string& thr, const std::string& base) {
      for (const char* part : {"seen", "unseen"}) {
        const std::string p = base + "/" + part;
        os << "| " << method_display_name(m) << " | " << thr << " | " << part << " | " << pct(at(j, p + "/tpr"))
           << " | " << pct(at(j, p + "/tnr")) << " | " << pct(at(j, p + "/balanced_accuracy")) << " | "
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
  os << "\nDetection time: first alarm as a share of the rollout, missed failures count 100 %.\n";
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

std::string render_report(const json& r) {
  std::ostringstream os;
  os << "# GUARD evaluation report\n\n";
  if (r.contains("dataset"))
    os << r["dataset"].value("episodes", 0) << " rollouts, overall policy success "
       << pct(at(r, "/dataset/success_rate")) << " %.\n\n";
  os << "## Table 1: failure-success separability (ROC-AUC)\n\n" << render_table1(r) << "\n";
  os << "## Online failure detection\n\n" << render_online_summary(r) << "\n";

  auto variant_table = [&](const char* key, const char* title, const char* first_col) {
    if (!r.contains(key)) return;
    os << "## " << title << "\n\n| " << first_col << " | Seen ROC-AUC (%) | Unseen ROC-AUC (%) |\n|---|---|---|\n";
    for (auto it = r[key].begin(); it != r[key].end(); ++it)
      os << "| " << it.key() << " | " << pct_sd(at(*it, "/mean/seen/roc_auc"), at(*it, "/std/seen/roc_auc")) << " | "
         << pct_sd(at(*it, "/mean/unseen/roc_auc"), at(*it, "/std/unseen/roc_auc")) << " |\n";
    os << "\n";
  };
  variant_table("table2", "Table 2: cache-ablation fraction and selection mode", "Variant");
  if (r.contains("leave_one_out") && r.contains("methods") && r["methods"].contains("guard")) {
    os << "## Leave-one-feature-out\n\n| Removed | Seen ROC-AUC (%) | Unseen ROC-AUC (%) |\n|---|---|---|\n";
    os << "| none (full) | " << pct(at(r["methods"]["guard"], "/mean/seen/roc_auc")) << " | "
       << pct(at(r["methods"]["guard"], "/mean/unseen/roc_auc")) << " |\n";
    for (auto it = r["leave_one_out"].begin(); it != r["leave_one_out"].end(); ++it)
      os << "| " << it.key() << " | " << pct(at(*it, "/mean/seen/roc_auc")) << " | " << pct(at(*it, "/mean/unseen/roc_auc"))
         << " |\n";
    os << "\n";
  }
  variant_table("saliency_target", "Saliency and ablation target: KV cache vs token embeddings", "Target");
  if (r.contains("methods") && r["methods"].contains("guard") && r["methods"]["guard"].contains("mean") &&
      r["methods"]["guard"]["mean"].contains("alpha_sweep")) {
    os << "## Sensitivity to the conformal level α (GUARD, unseen tasks)\n\n| α | TPR (%) | TNR (%) | Balanced acc. (%) |\n|---|---|---|---|\n";
    const auto& sw = r["methods"]["guard"]["mean"]["alpha_sweep"];
    for (auto it = sw.begin(); it != sw.end(); ++it)
      os << "| " << it.key() << " | " << pct(at(*it, "/unseen/tpr")) << " | " << pct(at(*it, "/unseen/tnr")) << " | "
         << pct(at(*it, "/unseen/balanced_accuracy")) << " |\n";
    os << "\n";
  }
  if (r.contains("overhead")) os << "## Computational overhead\n\n" << render_overhead(r["overhead"]) << "\n";
  if (r.contains("dataset") && r["dataset"].contains("per_task")) {
    os << "## Policy success per task\n\n| Task | Episodes | Success (%) |\n|---|---|---|\n";
    for (auto it = r["dataset"]["per_task"].begin(); it != r["dataset"]["per_task"].end(); ++it)
      os << "| " << it.key() << " | " << (*it)["episodes"] << " | " << pct(at(*it, "/success_rate")) << " |\n";
    os << "\n";
  }
  return os.str();
}

}  // namespace guard::eval
