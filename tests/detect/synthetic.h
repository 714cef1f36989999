// Synthetic GUARD-like rollout sets for the detector tests: the "guard" stream holds
// F = 7 features [S, B, E, G, theta, c, b]; failures show a drop in S after a
// low-sensitivity event.
#pragma once

#include <random>
#include <string>

#include "guard/core/rollout_features.h"
#include "guard/detect/feature_layout.h"

namespace guard::testing {

// The stream the detector tests read.
inline const std::string kStream = streams::kGuard;

// The (T, 7) feature stream of rollout r.
inline FeatureStream& features(RolloutFeatures& r) { return r.streams.at(kStream); }
inline const FeatureStream& features(const RolloutFeatures& r) { return r.streams.at(kStream); }

// n rollouts (every other one a failure), lengths in [T_min, T_max], calibration c_t = 1 for
// t in [2, 6]; a failure has its first LSE at t_lse in [T/3, 2T/3] after which S drops by `drop`.
inline RolloutSet synthetic_set(int n, uint64_t seed, int T_min = 40, int T_max = 60, float drop = 0.5f) {
  std::mt19937_64 rng(seed);
  std::normal_distribution<float> g(0.f, 1.f);
  std::uniform_int_distribution<int> len(T_min, T_max);
  RolloutSet s;
  for (int i = 0; i < n; ++i) {
    RolloutFeatures e;
    e.id = "ep" + std::to_string(i);
    e.task_id = i % 4;
    e.failed = i % 2 == 1;
    FeatureStream& x = e.streams[kStream];
    x.step_shape = {7};
    const int T = len(rng);
    std::uniform_int_distribution<int> when(T / 3, 2 * T / 3);
    const int t_lse = e.failed ? when(rng) : T + 1;
    for (int t = 0; t < T; ++t) {
      const bool after = t >= t_lse;
      const float S = 1.0f + 0.1f * g(rng) - (after ? drop : 0.f);
      const float B = 1.0f + 0.1f * g(rng);
      const float E = 2.0f + 0.1f * g(rng);
      const float theta = 0.7f + 0.02f * g(rng);
      const float c = (t >= 2 && t <= 6) ? 1.f : 0.f;
      const float b = (t == t_lse || (after && S < theta)) ? 1.f : 0.f;
      for (float v : {S, B, E, S / E, theta, c, b}) x.data.push_back(v);
    }
    calibration_from_feature(e, kStream, 5);
    s.rollouts.push_back(std::move(e));
  }
  return s;
}

}  // namespace guard::testing
