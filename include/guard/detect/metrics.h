// Detection metrics: ROC-AUC of episode scores, TPR/TNR/balanced accuracy and
// normalised detection time of alarms, and their sweep over alpha (paper 4.3).
#pragma once

#include <cstddef>
#include <vector>

#include "guard/detect/alarm.h"
#include "guard/detect/conformal.h"

namespace guard {

// ROC-AUC with failures (label 1) positive and ties counted 1/2 (Mann-Whitney with mid-ranks).
// Throws when a class is missing, sizes differ, a label is not 0/1 or a score is NaN.
double roc_auc(const std::vector<double>& scores, const std::vector<int>& labels);

// Thresholded metrics of a set of alarm outcomes.
struct DetectionMetrics {
  std::size_t n_pos = 0;             // failures
  std::size_t n_neg = 0;             // successes
  std::size_t true_pos = 0;          // failures with an alarm
  std::size_t true_neg = 0;          // successes without an alarm
  double tpr = 0.0;                  // true_pos / n_pos (NaN when n_pos = 0)
  double tnr = 0.0;                  // true_neg / n_neg (NaN when n_neg = 0)
  double balanced_accuracy = 0.0;    // (TPR + TNR)/2 (NaN when either is)
  double mean_detection_time = 0.0;  // mean d_i over failures, missed = 1 (NaN when n_pos = 0)
};

// Metrics of alarms[i] against labels[i] (1 = failure). Throws on size mismatch or an empty set.
DetectionMetrics detection_metrics(const std::vector<AlarmResult>& alarms, const std::vector<int>& labels);

// Metrics at one alpha.
struct AlphaPoint {
  double alpha = 0.0;         // miscoverage level
  double lambda = 0.0;        // conformal multiplier used
  DetectionMetrics metrics;   // at that level
};

// Alarm rule + metrics for each alpha on the given curves.
std::vector<AlphaPoint> alpha_sweep(const std::vector<ScoreCurve>& curves, const std::vector<int>& labels,
                                    const FunctionalConformalBand& band, const std::vector<double>& alphas);

}  // namespace guard
