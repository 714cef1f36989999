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

EpisodeTargets from_first_lse(const Episode& ep, const TargetConfig& cfg) {
  if (cfg.lse_index < -1 || cfg.lse_index >= ep.n_features)
    throw std::invalid_argument("from_first_lse: episode '" + ep.id + "': lse_index " +
                                std::to_string(cfg.lse_index) + " outside [-1, " + std::to_string(ep.n_features - 1) +
                                "]");
  const std::size_t T = ep.length();
  EpisodeTargets out;
  out.y.assign(T, 0.0f);
  if (!ep.failed) return out;
  // b_t from its feature column, or (a stream without b, e.g. leave-one-out's) from ep.lse,
  // so dropping b as an input leaves the targets as they were
  const bool from_flags = cfg.lse_index < 0 && ep.lse.size() == T;
  for (std::size_t t = 0; (cfg.lse_index >= 0 || from_flags) && t < T; ++t)
    if (from_flags ? ep.lse[t] != 0 : ep.at(t, cfg.lse_index) > 0.5f) {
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

SetTargets from_first_lse(const EpisodeSet& set, const TargetConfig& cfg) {
  SetTargets out;
  out.episodes.reserve(set.size());
  for (const auto& ep : set.episodes) {
    out.episodes.push_back(from_first_lse(ep, cfg));
    const auto& e = out.episodes.back();
    out.n_failures += ep.failed ? 1 : 0;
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
