// The reference rows "length" and "chance" (reference_scorers.h).
#include "guard/baselines/reference_scorers.h"

#include <stdexcept>

#include "json_util.h"

namespace guard::baselines {

// splitmix64 of the rollout id and the seed -> U(0, 1).
double chance_uniform(const std::string& id, std::uint64_t seed) {
  std::uint64_t h = 1469598103934665603ull ^ seed;
  for (unsigned char ch : id) h = (h ^ ch) * 1099511628211ull;
  std::uint64_t z = h + 0x9E3779B97F4A7C15ull;
  z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
  z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
  z ^= z >> 31;
  return static_cast<double>(z >> 11) * (1.0 / 9007199254740992.0);
}

std::vector<std::string> ReferenceConfig::problems() const {
  std::vector<std::string> p;
  for (auto& q : threshold.problems()) p.push_back("threshold: " + q);
  if (threshold.rule == ThresholdRule::kMethod) p.push_back("threshold: rule must be modulation_band or max_quantile");
  return p;
}

ReferenceConfig reference_config_from_json(const nlohmann::json& j, ReferenceConfig base) {
  detail::JsonReader rd(j, base.kind == ReferenceKind::kLength ? "length" : "chance");
  rd.get("seed", base.seed);
  std::vector<std::string> extra;
  if (const auto* t = rd.raw("threshold")) {
    try {
      base.threshold = threshold_from_json(*t, base.threshold);
    } catch (const std::exception& e) {
      extra.push_back(e.what());
    }
  }
  for (auto& p : base.problems()) extra.push_back(p);
  rd.finish(extra);
  return base;
}

ReferenceScorer::ReferenceScorer(const ReferenceConfig& cfg) : cfg_(cfg) {
  const auto p = cfg_.problems();
  if (!p.empty()) throw std::invalid_argument(method() + ": invalid config: " + p.front());
}

nlohmann::json ReferenceScorer::config() const { return {{"seed", cfg_.seed}, {"threshold", to_json(cfg_.threshold)}}; }

void ReferenceScorer::fit(const RolloutSet&, const std::vector<std::size_t>& train) {
  if (train.empty()) throw std::invalid_argument(method() + ": empty training split");
  reset_calibration();
  fitted_ = true;
}

std::vector<double> ReferenceScorer::step_scores(const RolloutFeatures& r) const {
  if (!fitted_) throw std::logic_error(method() + ": step_scores() before fit()");
  const std::size_t T = r.length();
  std::vector<double> s(T);
  const double u = cfg_.kind == ReferenceKind::kChance ? chance_uniform(r.id, cfg_.seed) : 0.0;
  for (std::size_t t = 0; t < T; ++t) s[t] = cfg_.kind == ReferenceKind::kLength ? static_cast<double>(t + 1) : u;
  return s;
}

void ReferenceScorer::save_state(nlohmann::json& state, std::map<std::string, io::StTensor>&) const {
  state = {{"fitted", fitted_}};
}

void ReferenceScorer::load_state(const nlohmann::json& state, const io::Safetensors&, const std::string&) {
  fitted_ = state.value("fitted", false);
}

}  // namespace guard::baselines
