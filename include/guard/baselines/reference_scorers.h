// Reference rows that know nothing about the robot: every comparison carries
// them, so a protocol that leaks the outcome through time shows it.
//
//   "length": s_t = t + 1, the chunk steps seen so far. Its episode score is the
//             number of steps scored, so it measures how much an episode's length
//             (or the horizon a protocol scores it on) tells about its outcome.
//   "chance": s_t = u for every t, u ~ U(0, 1) drawn from (seed, rollout id): the
//             score of a detector that knows nothing at all (ROC-AUC 0.5 in
//             expectation on any protocol).
// Both go through the same fit / calibrate / alarm path as every method.
#pragma once

#include <cstdint>
#include <string>

#include "guard/baselines/failure_scorer.h"

namespace guard::baselines {

enum class ReferenceKind { kLength, kChance };

// The chance row's u for one rollout id and seed: U(0, 1), a hash of both (the
// same u in every split, so a draw is one know-nothing scorer; other seeds give
// its null distribution).
double chance_uniform(const std::string& id, std::uint64_t seed);

struct ReferenceConfig {
  ReferenceKind kind = ReferenceKind::kLength;
  std::uint64_t seed = 0;     // chance: the draw of u
  ThresholdConfig threshold;  // modulation band over t, as SAFE's

  std::vector<std::string> problems() const;
};

// Parses {"seed", "threshold"} over base; throws listing unknown keys.
ReferenceConfig reference_config_from_json(const nlohmann::json& j, ReferenceConfig base);

class ReferenceScorer : public FailureScorer {
 public:
  explicit ReferenceScorer(const ReferenceConfig& cfg);
  std::string method() const override { return cfg_.kind == ReferenceKind::kLength ? "length" : "chance"; }
  nlohmann::json config() const override;
  std::vector<std::string> required_streams() const override { return {}; }
  // Nothing to learn; marks the scorer fitted (throws on an empty split).
  void fit(const RolloutSet& set, const std::vector<std::size_t>& train) override;
  bool fitted() const override { return fitted_; }
  std::vector<double> step_scores(const RolloutFeatures& r) const override;

 protected:
  const ThresholdConfig& threshold_config() const override { return cfg_.threshold; }
  void save_state(nlohmann::json& state, std::map<std::string, io::StTensor>& arrays) const override;
  void load_state(const nlohmann::json& state, const io::Safetensors& arrays, const std::string& where) override;

 private:
  ReferenceConfig cfg_;
  bool fitted_ = false;
};

}  // namespace guard::baselines
