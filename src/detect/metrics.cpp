// ROC-AUC, thresholded metrics, alpha sweep.
#include "guard/detect/metrics.h"

#include <algorithm>
#include <cmath>
#include <numeric>
#include <stdexcept>

namespace guard {

double roc_auc(const std::vector<double>& scores, const std::vector<int>& labels) {
  if (scores.size() != labels.size())
    throw std::invalid_argument("roc_auc: " + std::to_string(scores.size()) + " scores but " +
                                std::to_string(labels.size()) + " labels");
  const std::size_t n = scores.size();
  double n_pos = 0, n_neg = 0;
  for (std::size_t i = 0; i < n; ++i) {
    if (labels[i] != 0 && labels[i] != 1)
      throw std::invalid_argument("roc_auc: label " + std::to_string(i) + " must be 0 or 1, got " +
                                  std::to_string(labels[i]));
    if (std::isnan(scores[i])) throw std::invalid_argument("roc_auc: score " + std::to_string(i) + " is NaN");
    (labels[i] ? n_pos : n_neg) += 1;
  }
  if (n_pos == 0 || n_neg == 0)
    throw std::invalid_argument("roc_auc: need both classes, got " + std::to_string(static_cast<long>(n_pos)) +
                                " failures and " + std::to_string(static_cast<long>(n_neg)) + " successes");
  // mid-ranks (1-based) over tied groups
  std::vector<std::size_t> order(n);
  std::iota(order.begin(), order.end(), 0);
  std::sort(order.begin(), order.end(), [&](std::size_t a, std::size_t b) { return scores[a] < scores[b]; });
  double rank_sum_pos = 0.0;
  for (std::size_t i = 0; i < n;) {
    std::size_t j = i;
    while (j + 1 < n && scores[order[j + 1]] == scores[order[i]]) ++j;
    const double mid = 0.5 * (static_cast<double>(i + 1) + static_cast<double>(j + 1));
    for (std::size_t k = i; k <= j; ++k)
      if (labels[order[k]]) rank_sum_pos += mid;
    i = j + 1;
  }
  return (rank_sum_pos - n_pos * (n_pos + 1.0) / 2.0) / (n_pos * n_neg);
}

DetectionMetrics detection_metrics(const std::vector<AlarmResult>& alarms, const std::vector<int>& labels) {
  if (alarms.size() != labels.size())
    throw std::invalid_argument("detection_metrics: " + std::to_string(alarms.size()) + " alarm results but " +
                                std::to_string(labels.size()) + " labels");
  if (alarms.empty()) throw std::invalid_argument("detection_metrics: empty set of rollouts");
  DetectionMetrics m;
  double dsum = 0.0;
  for (std::size_t i = 0; i < alarms.size(); ++i) {
    if (labels[i] == 1) {
      ++m.n_pos;
      if (alarms[i].alarm) ++m.true_pos;
      dsum += alarms[i].alarm ? alarms[i].detection_time : 1.0;
    } else if (labels[i] == 0) {
      ++m.n_neg;
      if (!alarms[i].alarm) ++m.true_neg;
    } else {
      throw std::invalid_argument("detection_metrics: label " + std::to_string(i) + " must be 0 or 1");
    }
  }
  const double nan = std::nan("");
  m.tpr = m.n_pos ? static_cast<double>(m.true_pos) / static_cast<double>(m.n_pos) : nan;
  m.tnr = m.n_neg ? static_cast<double>(m.true_neg) / static_cast<double>(m.n_neg) : nan;
  m.balanced_accuracy = 0.5 * (m.tpr + m.tnr);
  m.mean_detection_time = m.n_pos ? dsum / static_cast<double>(m.n_pos) : nan;
  return m;
}

std::vector<AlphaPoint> alpha_sweep(const std::vector<ScoreCurve>& curves, const std::vector<int>& labels,
                                    const FunctionalConformalBand& band, const std::vector<double>& alphas) {
  std::vector<AlphaPoint> out;
  out.reserve(alphas.size());
  for (double a : alphas) {
    std::vector<AlarmResult> alarms;
    alarms.reserve(curves.size());
    for (const auto& c : curves) alarms.push_back(first_alarm(c, band, a));
    out.push_back({a, band.lambda(a), detection_metrics(alarms, labels)});
  }
  return out;
}

}  // namespace guard
