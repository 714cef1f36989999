// Per-timestep training targets for the temporal failure classifier
// (paper eq. "from_first_lse"): successes are all 0, failures switch to 1 at the
// first low-sensitivity event.
#pragma once

#include <cstddef>
#include <string>
#include <vector>

#include "guard/detect/feature_layout.h"

namespace guard {

// What a failed episode without any low-sensitivity event (b_t = 1) is labelled.
enum class NoLseRule {
  kAllPositive,  // y_t = 1 for every t (the trajectory label, as for a failure seen from t=0)
  kLastStep,     // y_t = 1 only at the final step
  kExclude,      // the episode gets no targets and is left out of training
};

// Options of from_first_lse.
struct TargetConfig {
  int lse_index = 6;                         // feature index of b_t in x_t (GUARD layout default);
                                             // -1: the stream has no b_t column: b_t comes from the rollout's
                                             // lse flags, and without them every failure takes the no-LSE rule
  NoLseRule no_lse = NoLseRule::kAllPositive;  // rule for failures with no LSE (counted)

  // Every problem for streams of n_features features.
  std::vector<std::string> problems(int n_features) const;
};

// Targets of one episode and what happened.
struct EpisodeTargets {
  std::vector<float> y;      // (T,) targets in {0,1}; empty when excluded
  long t_lse = -1;           // first t with b_t = 1 on a failure, -1 if none / success
  bool no_lse_failure = false;  // failure without any LSE (rule applied)
};

// from_first_lse targets of rollout r's (T, F) stream `stream`: success -> all 0; failure -> 0
// before t_LSE = min{t: b_t = 1}, 1 from t_LSE on; a failure with no LSE follows cfg.no_lse.
EpisodeTargets from_first_lse(const RolloutFeatures& r, const std::string& stream, const TargetConfig& cfg);

// Targets for a whole set, plus how many failures had no LSE.
struct SetTargets {
  std::vector<EpisodeTargets> episodes;  // one per rollout, in order
  std::size_t n_failures = 0;            // failed episodes
  std::size_t n_no_lse_failures = 0;     // failed episodes where the no-LSE rule applied
  std::size_t n_excluded = 0;            // episodes with empty targets (kExclude)
};

// from_first_lse for every rollout of `set`.
SetTargets from_first_lse(const RolloutSet& set, const std::string& stream, const TargetConfig& cfg);

// Parses "all_positive" | "last_step" | "exclude" (throws naming the accepted values).
NoLseRule parse_no_lse_rule(const std::string& name);
// The name accepted by parse_no_lse_rule.
std::string to_string(NoLseRule rule);

}  // namespace guard
