// Task-held-out splits (paper appendix "Evaluation Benchmarks"): each split
// holds out whole tasks as unseen; the seen tasks' episodes are split 60/40
// into train and eval-seen, stratified by success. No episode is in two
// partitions of a split.
#pragma once

#include <cstddef>
#include <cstdint>
#include <vector>

#include "guard/baselines/rollout_features.h"

namespace guard::eval {

struct TaskSplit {
  int index = 0;
  std::vector<int> seen_tasks, unseen_tasks;   // task ids, sorted
  std::vector<std::size_t> train;              // seen-task episodes for fitting
  std::vector<std::size_t> eval_seen;          // held-out seen-task episodes (selection, calibration)
  std::vector<std::size_t> eval_unseen;        // every episode of the unseen tasks
};

struct SplitConfig {
  int n_splits = 3;
  int n_unseen = 3;              // tasks held out per split
  double train_fraction = 0.6;   // of each seen task's successes and failures
  std::uint64_t seed = 0;
};

// The splits: tasks are shuffled once (seeded) and split i holds out tasks
// [i n_unseen, (i+1) n_unseen) of that order (wrapping), so splits hold out
// different tasks. Throws when there are not more tasks than n_unseen.
std::vector<TaskSplit> make_splits(const baselines::RolloutSet& set, const SplitConfig& config);

}  // namespace guard::eval
