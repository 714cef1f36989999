// Task-held-out splits (paper appendix "Evaluation Benchmarks"): each split
// holds out whole tasks as unseen; the seen tasks' episodes are split three
// ways, stratified by task and outcome: train (fitting), selection
// (hyper-parameters, thresholds, GUARD's band) and seen-test (reported only).
// No episode is in two partitions of a split, and nothing reported on
// seen-test or unseen was used to choose anything.
#pragma once

#include <cstddef>
#include <cstdint>
#include <map>
#include <string>
#include <vector>

#include "guard/core/rollout_features.h"

namespace guard::eval {

struct TaskSplit {
  int index = 0;
  std::vector<int> seen_tasks, unseen_tasks;   // task ids, sorted
  std::vector<std::size_t> train;              // seen-task episodes for fitting
  std::vector<std::size_t> selection;          // seen-task episodes for choosing configurations and calibrating
  std::vector<std::size_t> seen_test;          // seen-task episodes, reported only
  std::vector<std::size_t> unseen;             // every episode of the unseen tasks
};

struct SplitConfig {
  int n_splits = 10;
  int n_unseen = 3;                // tasks (or, with task_groups, whole groups) held out per split
  double train_fraction = 0.5;     // of each seen (task, outcome) stratum
  double selection_fraction = 0.25;  // of each stratum; the rest is seen-test
  std::uint64_t seed = 0;
  // Task id -> group (e.g. the task's skill). Empty: every task is its own unit. Otherwise the
  // held-out units are whole groups: a split holds out n_unseen groups and every task in them,
  // so a monitor is tested on a skill none of its training episodes showed. Every task of the
  // rollouts must have a group.
  std::map<int, std::string> task_groups;
};

// The splits. The held-out sets are distinct: the first ceil(units / n_unseen)
// splits take consecutive blocks of one seeded shuffle of the units (tasks, or the
// groups of task_groups in name order; wrapping), so every unit is held out at
// least once; further splits draw seeded random sets not used before. Within a (task, outcome) stratum of n
// episodes, round(train_fraction n) go to train and round(selection_fraction n)
// to selection (each part at least 1 when n >= 3), the rest to seen-test.
// Throws when there are not more units than n_unseen, when the fractions leave
// no seen-test share, when more distinct splits are asked for than exist, or when
// task_groups is given and misses a task.
std::vector<TaskSplit> make_splits(const RolloutSet& set, const SplitConfig& config);

}  // namespace guard::eval
