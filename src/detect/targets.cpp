// from_first_lse targets.
#include "guard/detect/targets.h"

#include <stdexcept>

namespace guard {

std::vector<std::string> TargetConfig::problems(int n_features) const {
  std::vector<std::string> out;
  if (lse_index < -1 || lse_index >= n_features)
    out.push_back("targets: lse_index " + std::to_string(lse_index) + " outside [-1, " +
                  std::to_string(n_features - 1) + "] (the feature holding b_t, -1: none)");
  return out;
}

EpisodeTargets from_first_lse(const RolloutFeatures& r, const std::string& stream, const TargetConfig& cfg) {
  const FeatureStream& x = feature_matrix(r, stream);  // (T, F)
  const int F = static_cast<int>(x.step_shape[0]);
  if (cfg.lse_index < -1 || cfg.lse_index >= F)
    throw std::invalid_argument("from_first_lse: rollout '" + r.id + "': lse_index " + std::to_string(cfg.lse_index) +
                                " outside [-1, " + std::to_string(F - 1) + "]");
  const std::size_t T = x.length();
  EpisodeTargets out;
  out.y.assign(T, 0.0f);
  if (!r.failed) return out;
  // b_t from its feature column, or (a stream without b, e.g. leave-one-out's) from r.lse,
  // so dropping b as an input leaves the targets as they were
  const bool from_flags = cfg.lse_index < 0 && r.lse.size() == T;
  for (std::size_t t = 0; (cfg.lse_index >= 0 || from_flags) && t < T; ++t)
    if (from_flags ? r.lse[t] != 0 : x.step(t)[cfg.lse_index] > 0.5f) {
      out.t_lse = static_cast<long>(t);
      break;
    }
  if (out.t_lse >= 0) {
    for (std::size_t t = static_cast<std::size_t>(out.t_lse); t < T; ++t) out.y[t] = 1.0f;
    return out;
  }
  out.no_lse_failure = true;
  switch (cfg.no_lse) {
    case NoLseRule::kAllPositive:
      out.y.assign(T, 1.0f);
      break;
    case NoLseRule::kLastStep:
      if (T > 0) out.y[T - 1] = 1.0f;
      break;
    case NoLseRule::kExclude:
      out.y.clear();
      break;
  }
  return out;
}

SetTargets from_first_lse(const RolloutSet& set, const std::string& stream, const TargetConfig& cfg) {
  SetTargets out;
  out.episodes.reserve(set.size());
  for (const auto& r : set.rollouts) {
    out.episodes.push_back(from_first_lse(r, stream, cfg));
    const auto& e = out.episodes.back();
    out.n_failures += r.failed ? 1 : 0;
    out.n_no_lse_failures += e.no_lse_failure ? 1 : 0;
    out.n_excluded += e.y.empty() ? 1 : 0;
  }
  return out;
}

NoLseRule parse_no_lse_rule(const std::string& name) {
  if (name == "all_positive") return NoLseRule::kAllPositive;
  if (name == "last_step") return NoLseRule::kLastStep;
  if (name == "exclude") return NoLseRule::kExclude;
  throw std::invalid_argument("no_lse rule: expected all_positive, last_step or exclude, got '" + name + "'");
}

std::string to_string(NoLseRule rule) {
  switch (rule) {
    case NoLseRule::kAllPositive: return "all_positive";
    case NoLseRule::kLastStep: return "last_step";
    case NoLseRule::kExclude: return "exclude";
  }
  return "?";
}

}  // namespace guard
