// Synthetic rollouts with every baseline stream, for tests and benchmarks. A failed
// rollout carries an anomaly from its onset step on in every stream, each built for
// one method family's signal:
//   embedding / pre_velocity: the mean moves by `shift` along a fixed random direction;
//   action_samples: chunk means jump between calls (temporal inconsistency) and spread;
//   ee_samples: sample spread grows (higher action-chunk entropy);
//   executed_chunk: sample 0 of action_samples;
//   guard: [S, B, E, G, theta, c, b] with c = 1 for the first calib_steps steps and
//          b_t = 1 and a raised S after onset on failures.
#pragma once

#include <cstdint>
#include <string>
#include <vector>

#include "guard/core/rollout_features.h"

namespace guard::baselines {

// Shape and difficulty of the synthetic set.
struct SyntheticConfig {
  int n_rollouts = 100;
  double fail_fraction = 0.5;
  int n_tasks = 4;
  int min_steps = 20, max_steps = 30;   // T drawn uniformly in [min, max]
  int embed_dim = 16;                   // D
  int flow_steps = 2, horizon = 8, width = 8;  // pre_velocity (K, H, W); horizon is also the chunk H
  bool pool_pre_velocity = false;       // emit pre_velocity as (K, W), the horizon mean (as guard rollout records)
  int samples = 8;                      // B
  int action_dim = 4;                   // A (last = gripper)
  int execution_horizon = 4;            // k
  double onset_fraction = 0.4;          // anomaly from round(onset_fraction * T) on
  double shift = 2.0;                   // embedding / pre-velocity anomaly size (in noise std)
  double inconsistency = 0.5;           // action chunk jump std on failures (successes: 0.02 noise)
  double ee_spread = 0.15;              // ee sample std on failures (successes: 0.005)
  int calib_steps = 2;                  // GUARD calibration phase
  bool with_guard_stream = true;        // emit the "guard" stream and calib flags
  std::uint64_t seed = 0;

  // Every problem.
  std::vector<std::string> problems() const;
};

// Builds the set (deterministic for a seed; the first round(fail_fraction * n) ... interleaved labels).
RolloutSet make_synthetic_rollouts(const SyntheticConfig& cfg);

}  // namespace guard::baselines
