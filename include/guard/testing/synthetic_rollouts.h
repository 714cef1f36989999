// A synthetic monitored-rollout file with the real layout (docs/rollout.md),
// for tests and `guard bench evaluate`: failed episodes show GUARD's
// low-sensitivity signature (S drops after a failure onset) and the
// baselines' signals (embedding shift, wider action samples) after the same
// onset; task-specific offsets make unseen tasks harder than seen ones.
#pragma once

#include <cstdint>
#include <string>

namespace guard::eval {

struct SyntheticRolloutConfig {
  int n_tasks = 10;
  int episodes_per_task = 8;
  int min_chunks = 14, max_chunks = 22;  // T per episode
  double failure_rate = 0.5;
  double signal = 1.0;                   // strength of every failure signal (0 = none)
  int failure_extra_chunks = -1;         // >= 0: failures last max_chunks + this (as failures that run
                                         // to the step limit), successes min..max; -1: both min..max
  int calib_start = 2, calib_end = 4;    // GUARD calibration window
  std::uint64_t seed = 0;
};

// Writes the file (overwriting); returns the number of episodes.
int write_synthetic_rollouts(const std::string& path, const SyntheticRolloutConfig& config);

}  // namespace guard::eval
