// Statistics of the comparison: ROC-AUC within tasks, the paired bootstrap of
// a difference in mean ROC-AUC over splits, and percentile intervals.
#pragma once

#include <cstddef>
#include <cstdint>
#include <vector>

namespace guard::eval {

// One method's episode scores on one split's reported episodes.
struct ScoredEpisodes {
  std::vector<double> scores;  // (n,)
  std::vector<int> labels;     // (n,) 1 = failure
  std::vector<int> tasks;      // (n,) task ids (within-task AUC); may be empty
};

// ROC-AUC over the pairs (failure, success) of the same task, ties 1/2: tasks
// with one class only contribute no pair. NaN when no task has both classes.
// A score that is constant within each task gives exactly 0.5.
double within_task_auc(const std::vector<double>& scores, const std::vector<int>& labels, const std::vector<int>& tasks);

// within_task_auc (within) or the pooled ROC-AUC, NaN where it is undefined (no pair of one
// task, or a class missing).
double auc_or_nan(const std::vector<double>& scores, const std::vector<int>& labels, const std::vector<int>& tasks,
                  bool within);

// Balanced accuracy within tasks: the mean over tasks of (TPR_k + TNR_k) / 2,
// each task weighted by its (failure, success) pairs; tasks with one class only
// are left out (NaN when none has both). It is within_task_auc of the alarm
// indicator, so an alarm rule that depends only on the task and the time (the
// length row's band) gives exactly 0.5, whatever the tasks' horizons and mix.
double within_task_balanced_accuracy(const std::vector<bool>& alarms, const std::vector<int>& labels,
                                     const std::vector<int>& tasks);

// A point estimate with a percentile interval.
struct Interval {
  double estimate = 0, lo = 0, hi = 0;  // NaN when undefined
  int n_resamples = 0;                  // resamples with a defined value
};

// `estimate` with the central `level` percentile range of `draws` (linear
// interpolation; non-finite draws dropped; lo = hi = NaN when none is left or
// when `estimate` is not finite).
Interval percentile_interval(double estimate, std::vector<double> draws, double level = 0.95);

// GUARD-minus-baseline style difference of the mean ROC-AUC over splits,
// mean_s AUC(a_s) - mean_s AUC(b_s), with a paired bootstrap interval: each
// resample draws, in every split and within each outcome, episodes with
// replacement (the same draw for a and b, which must score the same episodes
// in the same order). Splits with a single class are left out. `within_task`
// uses within_task_auc instead of the pooled AUC.
Interval paired_auc_difference(const std::vector<ScoredEpisodes>& a, const std::vector<ScoredEpisodes>& b,
                               int n_resamples, std::uint64_t seed, double level = 0.95, bool within_task = false);

// Mean of per-unit values with a bootstrap interval over units (e.g. splits).
Interval mean_interval(const std::vector<double>& values, int n_resamples, std::uint64_t seed, double level = 0.95);

// Mean over episodes of per-episode values, grouped by episode, with a bootstrap
// interval over episodes (values: one vector per episode; each episode's own mean
// is weighted by its count, i.e. the pooled mean of all values).
Interval pooled_mean_interval(const std::vector<std::vector<double>>& per_episode, int n_resamples, std::uint64_t seed,
                              double level = 0.95);

}  // namespace guard::eval
