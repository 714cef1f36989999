#include "guard/eval/figures.h"

#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <map>
#include <stdexcept>

#include "guard/eval/report.h"
#include "guard/probe/guard_probe.h"
#include "eval/gnuplot.h"

namespace guard::eval {

namespace {

using nlohmann::json;
namespace fs = std::filesystem;

double at(const json& j, const std::string& ptr) {
  const json::json_pointer p(ptr);
  if (!j.contains(p) || !j[p].is_number()) return std::nan("");
  return j[p].get<double>();
}

using detail::run_gnuplot;

std::string fmt(double x) {
  if (!std::isfinite(x)) return "NaN";
  char b[32];
  std::snprintf(b, sizeof b, "%.6g", x);
  return b;
}

}  // namespace

std::vector<std::string> render_figures(const json& r, const RolloutDataset& data, const std::string& dir) {
  fs::create_directories(dir);
  const fs::path dd = detail::figure_data_dir(dir);  // scripts and data: the figures folder holds PNGs only
  std::vector<std::string> out;

  // 1. online detection on unseen tasks: mean balanced accuracy within tasks with its sd over splits
  if (r.contains("methods")) {
    std::ofstream d(dd / "online_detection.dat");
    d << "# method balanced_accuracy_within_task_unseen sd detection_time_unseen sd (percent, over splits)\n";
    for (auto it = r["methods"].begin(); it != r["methods"].end(); ++it) {
      const auto& m = it.value();
      if (it.key() == "guard" && m.contains("mean") && m["mean"].contains("alphas")) {
        for (auto a = m["mean"]["alphas"].begin(); a != m["mean"]["alphas"].end(); ++a) {
          const std::string p = "/std/alphas/" + a.key() + "/unseen/";
          d << "\"GUARD α=" << a.key() << "\" " << fmt(100 * at(*a, "/unseen/balanced_accuracy_within_task")) << " "
            << fmt(100 * at(m, p + "balanced_accuracy_within_task")) << " " << fmt(100 * at(*a, "/unseen/detection_time")) << " "
            << fmt(100 * at(m, p + "detection_time")) << "\n";
        }
      } else if (std::isfinite(at(m, "/mean/unseen/balanced_accuracy_within_task"))) {
        d << "\"" << method_display_name(it.key()) << "\" " << fmt(100 * at(m, "/mean/unseen/balanced_accuracy_within_task"))
          << " " << fmt(100 * at(m, "/std/unseen/balanced_accuracy_within_task")) << " " << fmt(100 * at(m, "/mean/unseen/detection_time"))
          << " " << fmt(100 * at(m, "/std/unseen/detection_time")) << "\n";
      }
    }
    d.close();
    out.push_back(run_gnuplot(dir, "online_detection",
                              "set title 'Online failure detection, unseen tasks (mean ± sd over splits)'\n"
                              "set style fill solid 0.7\nset boxwidth 0.6\nset yrange [0:105]\nset y2range [0:105]\n"
                              "set ytics nomirror\nset y2tics\nset ylabel 'balanced accuracy within tasks (%)'\n"
                              "set y2label 'detection time (% of the scored horizon)'\nset xtics rotate by -50 font 'Sans,9'\n"
                              "set bmargin 9\nset key outside top center horizontal\nset offsets 0.6, 0.6, 0, 0\n"
                              "plot 'online_detection.dat' using 0:2:3:xtic(1) with boxerrorbars lc rgb '#4a7ebb' title 'balanced accuracy within tasks', \\\n"
                              "     '' using ($0+0.25):4:5 axes x1y2 with yerrorbars pt 7 ps 1.2 lc rgb '#d9534f' title 'detection time'\n",
                              1200, 660));
  }

  // 2. alpha sensitivity
  if (r.contains("/methods/guard/mean/alpha_sweep"_json_pointer)) {
    std::ofstream d(dd / "alpha_sensitivity.dat");
    d << "# alpha tpr tnr balanced_accuracy_within_task (unseen, percent)\n";
    const auto& sw = r["methods"]["guard"]["mean"]["alpha_sweep"];
    for (auto it = sw.begin(); it != sw.end(); ++it)
      d << it.key() << " " << fmt(100 * at(*it, "/unseen/tpr")) << " " << fmt(100 * at(*it, "/unseen/tnr")) << " "
        << fmt(100 * at(*it, "/unseen/balanced_accuracy_within_task")) << "\n";
    d.close();
    out.push_back(run_gnuplot(dir, "alpha_sensitivity",
                              "set title 'GUARD: conformal level α, unseen tasks (mean over splits)'\nset xlabel 'α'\nset ylabel '%'\n"
                              "set yrange [0:105]\nset xrange [0:*]\nset key bottom right\nset grid\n"
                              "plot 'alpha_sensitivity.dat' u 1:2 w lp pt 7 title 'TPR', '' u 1:3 w lp pt 5 title 'TNR', "
                              "'' u 1:4 w lp pt 9 lw 2 title 'balanced accuracy within tasks'\n"));
  }

  // 3. entropy-sensitivity phase plot, 4. failed episodes aligned at the first LSE
  {
    std::ofstream ok(dd / "phase_success.dat"), bad(dd / "phase_failure.dat");
    std::map<int, std::vector<std::array<double, 5>>> aligned;  // relative index -> rows of S, theta, E, B, G
    double e_max = 0, s_max = 0;
    for (const auto& ro : data.set.rollouts) {
      const auto& g = ro.stream(streams::kGuard);
      const std::size_t T = g.length();
      long lse = -1;
      for (std::size_t t = 0; t < T; ++t) {
        const float* x = g.step(t);
        (ro.failed ? bad : ok) << x[kGuardFeatureE] << " " << x[kGuardFeatureS] << "\n";
        e_max = std::max(e_max, double(x[kGuardFeatureE]));
        s_max = std::max(s_max, double(x[kGuardFeatureS]));
        if (lse < 0 && x[kGuardFeatureB] > 0.5) lse = static_cast<long>(t);
      }
      if (ro.failed && lse >= 0)
        for (std::size_t t = 0; t < T; ++t) {
          const float* x = g.step(t);
          aligned[static_cast<int>(static_cast<long>(t) - lse)].push_back(
              {x[kGuardFeatureS], x[kGuardFeatureTheta], x[kGuardFeatureE], x[kGuardFeatureBias], x[kGuardFeatureG]});
        }
    }
    ok.close();
    bad.close();
    std::string contours;
    for (double G : {0.05, 0.1, 0.2, 0.4})
      contours += ", " + fmt(G) + "*x with lines dt 2 lc rgb '#888888' notitle";
    out.push_back(run_gnuplot(dir, "entropy_sensitivity",
                              "set title 'Entropy-sensitivity phase plot (dashed: G = S/E iso-contours 0.05, 0.1, 0.2, 0.4)'\n"
                              "set xlabel 'attention entropy E'\nset ylabel 'sensitivity S'\nset xrange [0:" +
                                  fmt(e_max * 1.05 + 1e-6) + "]\nset yrange [0:" + fmt(s_max * 1.05 + 1e-6) +
                                  "]\nset key top right\n"
                                  "plot 'phase_success.dat' u 1:2 w points pt 7 ps 0.4 lc rgb '#4a7ebb' title 'success', "
                                  "'phase_failure.dat' u 1:2 w points pt 7 ps 0.4 lc rgb '#d9534f' title 'failure'" +
                                  contours + "\n"));
    std::ofstream a(dd / "failed_aligned_lse.dat");
    a << "# rel_index n mean_S sd_S mean_theta sd_theta mean_E sd_E mean_B sd_B mean_G sd_G\n";
    for (const auto& [rel, rows] : aligned) {
      if (rows.size() < 2) continue;
      a << rel << " " << rows.size();
      for (int k = 0; k < 5; ++k) {
        double m = 0, s = 0;
        for (const auto& row : rows) m += row[k];
        m /= rows.size();
        for (const auto& row : rows) s += (row[k] - m) * (row[k] - m);
        s = std::sqrt(s / (rows.size() - 1));
        a << " " << fmt(m) << " " << fmt(s);
      }
      a << "\n";
    }
    a.close();
    std::string plots;
    const char* names[] = {"S", "theta", "E", "B", "G"};
    std::string script =
        "set multiplot layout 1,5 title 'Failed episodes aligned at their first low-sensitivity event (LSE: b_t = 1, S_t below θ_t after calibration), mean ± sd' font 'Sans,10'\n"
        "set xlabel 'chunk steps from the first LSE'\n";
    for (int k = 0; k < 5; ++k) {
      const int mc = 3 + 2 * k, sc = 4 + 2 * k;
      script += "set title '" + std::string(names[k]) + "'\nset arrow 1 from 0, graph 0 to 0, graph 1 nohead dt 2 lc rgb 'red'\n" +
                "plot 'failed_aligned_lse.dat' u 1:($" + std::to_string(mc) + "-$" + std::to_string(sc) + "):($" +
                std::to_string(mc) + "+$" + std::to_string(sc) +
                ") w filledcurves fs transparent solid 0.3 lc rgb '#4a7ebb' notitle, '' u 1:" + std::to_string(mc) +
                " w l lw 2 lc rgb '#1f3f6f' notitle\n";
    }
    script += "unset multiplot\n";
    if (!aligned.empty()) out.push_back(run_gnuplot(dir, "failed_aligned_lse", script));
  }
  return out;
}

}  // namespace guard::eval
