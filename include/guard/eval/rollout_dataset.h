// Reads a monitored-rollout file (guard rollout, docs/rollout.md) into the
// streams every detector consumes: one RolloutSet whose rollouts
// carry the baselines' inputs and GUARD's stream of every probe variant.
#pragma once

#include <string>
#include <vector>

#include "guard/core/rollout_features.h"

namespace guard::eval {

// Stream name of a GUARD variant's (T, 7) features: "guard/<variant>".
std::string variant_stream(const std::string& variant);
// Stream name of GUARD's default stream with feature f removed: "guard/-<name>".
std::string drop_feature_stream(int feature);

struct RolloutDataset {
  RolloutSet set;           // in file order; streams::kGuard = the default variant
  std::vector<std::string> variants;   // recorded variant names (file order)
  std::vector<std::string> task_names; // by task id (registry index), "" where unseen in the file
  std::string default_variant;         // the variant behind streams::kGuard
  int n_action_steps = 0;              // actions executed per chunk (0: not recorded)
  std::string fingerprint;             // the run fingerprint (JSON, rollout_fingerprint); "" in version-1 files
  // Per rollout (set.rollouts order): the cache positions that are not padding
  // (guard/kinds != 3), the N of the attention entropy's bound ln N.
  std::vector<int> attended_positions;
};

struct DatasetOptions {
  std::string default_variant = "kv_top_10";
  bool leave_one_out_streams = true;   // add the 7 streams with one GUARD feature removed
  bool baselines = true;               // read the baselines' streams (false: GUARD's and the reference rows' only)
};

// Reads every complete episode; throws naming the file, episode and field on
// a malformed file. calib flags come from the default variant's c column.
RolloutDataset read_rollout_dataset(const std::string& path, const DatasetOptions& options = {});

}  // namespace guard::eval
