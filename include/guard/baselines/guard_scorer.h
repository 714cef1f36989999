// GUARD's own detector (guard/detect) behind the FailureScorer interface, so the
// evaluation scores it exactly like the competitors. The detect functions read the
// rollouts as they are: the (T, F) stream `stream` (default "guard", [S, B, E, G, theta,
// c, b]) and the rollout's calib flags (or the layout's calibration feature when calib
// is empty, guard::calibration_flags); nothing is converted. fit() trains the temporal classifier;
// calibrate() fits GUARD's functional conformal band on the successful calibration
// rollouts and assembles a guard::Detector. Step scores are the dense causal q(t),
// the episode score is GUARD's Q (mean over the (w, n) windows), the alarm is GUARD's rule.
#pragma once

#include <memory>
#include <string>
#include <vector>

#include "guard/baselines/failure_scorer.h"
#include "guard/detect/detector.h"

namespace guard::baselines {

// Settings: the detect area's configs.
struct GuardScorerConfig {
  std::string stream = streams::kGuard;  // (T, F)
  ClassifierConfig model;                // classifier (n_features is taken from the data)
  TrainConfig train;                     // optimisation, windows, targets
  ConformalConfig conformal;             // band grid
  double alpha = 0.1;                    // miscoverage level of the alarm
  FeatureLayout layout;                  // where c_t and b_t sit
  std::size_t horizon = 0;               // expected length for the online monitor (0 = longest calibration rollout)

  // Every problem.
  std::vector<std::string> problems() const;
};
// JSON of every setting except n_features (taken from the data): the classifier's
// architecture, the optimisation, windows and targets, the band, alpha, horizon and layout,
// so guard_config_from_json(to_json(c), {}) trains and scores exactly as c does.
nlohmann::json to_json(const GuardScorerConfig& c);
// Parses over `base`; throws listing unknown keys and bad values.
GuardScorerConfig guard_config_from_json(const nlohmann::json& j, GuardScorerConfig base);

// The GUARD adapter.
class GuardScorer : public FailureScorer {
 public:
  // An unfitted adapter.
  explicit GuardScorer(const GuardScorerConfig& cfg);
  // Wraps an already fitted and calibrated detector.
  explicit GuardScorer(const Detector& detector, const GuardScorerConfig& cfg = {});
  // The settings it was built with.
  const GuardScorerConfig& settings() const { return cfg_; }
  // The assembled detector (null before calibrate()).
  const Detector* detector() const { return det_.get(); }

  std::string method() const override { return "guard"; }
  nlohmann::json config() const override { return to_json(cfg_); }
  std::vector<std::string> required_streams() const override { return {cfg_.stream}; }
  void fit(const RolloutSet& set, const std::vector<std::size_t>& train) override;
  bool fitted() const override { return trained_ != nullptr || det_ != nullptr; }
  std::int64_t optimizer_steps() const override;
  std::vector<double> step_scores(const RolloutFeatures& r) const override;
  double episode_score(const RolloutFeatures& r) const override;
  void calibrate(const RolloutSet& set, const std::vector<std::size_t>& calib) override;
  bool calibrated() const override { return det_ != nullptr; }
  double threshold(std::size_t t) const override;
  AlarmResult alarm(const RolloutFeatures& r, std::size_t first) const override;
  using FailureScorer::alarm;
  void save(const std::string& prefix) const override;

 protected:
  const ThresholdConfig& threshold_config() const override { return thr_; }
  void save_state(nlohmann::json& state, std::map<std::string, io::StTensor>& arrays) const override;
  void load_state(const nlohmann::json& state, const io::Safetensors& arrays, const std::string& where) override;

 private:
  GuardScorerConfig cfg_;
  ThresholdConfig thr_;
  std::shared_ptr<TrainedClassifier> trained_;
  std::shared_ptr<Detector> det_;
  std::string load_prefix_;
};

}  // namespace guard::baselines
