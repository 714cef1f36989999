// Reads the baselines' streams out of a rollout file written by `guard rollout`
// (layout in docs/rollout.md) into a RolloutSet:
//   baselines/prefix_embedding (T, E)       -> "embedding"
//   baselines/pre_velocity     (T, K, W)    -> "pre_velocity" (horizon already pooled)
//   baselines/sampled_chunks   (T, B, H, A) -> "action_samples"
//   baselines/sampled_ee       (T, B, H, 3) -> "ee_samples"
//   baselines/executed_chunk   (T, H, A)    -> "executed_chunk"
//   guard/<variant>/features   (T, 7) f64   -> "guard" (float), calib = column c (index 5)
// Labels: failed = !success; task_id and the group name (id) from the episode group.
#pragma once

#include <string>

#include "guard/baselines/rollout_features.h"

namespace guard::baselines {

// Options of read_rollout_features.
struct RolloutReadOptions {
  std::string guard_variant = "kv_top_10";  // which probe variant becomes the "guard" stream ("" = none)
  bool skip_incomplete = true;              // skip groups without the commit marker (else fail)
  bool require_all = false;                 // fail when an episode lacks a baselines stream (else omit it)
};

// Reads every complete episode under /data; errors name the file, the episode and the field.
RolloutSet read_rollout_features(const std::string& path, const RolloutReadOptions& options = {});

}  // namespace guard::baselines
