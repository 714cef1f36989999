// LogpZO (Xu et al. 2025, FAIL-Detect), in SAFE's two-net version: a rectified-flow
// velocity net v(x, t) on the observation embedding O_t, trained with
// x0 = O, x1 ~ N(0, I), t ~ U(0, 1), x_t = x0 + t (x1 - x0), loss ||v(x_t, t) - (x1 - x0)||^2.
// Score: one Euler step from t = 0, z = O + v(O, 0), logpZO = ||z||^2; two-sided
// s_t = ||z_S||^2 - ||z_F||^2 with one net on successes and one on failures
// (one-sided: the success net only, FAIL-Detect's original).
// Deviation (documented): the velocity net is an MLP [x, t] -> hidden -> hidden -> D with
// SiLU in place of the reference 1-D conditional U-Net, and embeddings are standardised
// with the training split's per-feature mean and std before the flow.
#pragma once

#include <cstdint>
#include <memory>
#include <string>
#include <vector>

#include "guard/baselines/failure_scorer.h"

namespace guard::baselines {

// Settings (defaults: the published optimisation).
struct LogpZOConfig {
  std::string stream = streams::kEmbedding;  // (T, D)
  bool two_sided = true;      // success net minus failure net (SAFE's version)
  bool cumulative = false;    // cumulative sum of s_t
  bool standardize = true;    // per-feature z-scoring with training statistics
  int hidden = 256;           // MLP width (two hidden layers)
  double lr = 1e-4;           // Adam
  int batch_size = 128;
  int epochs = 200;
  int max_steps = 0;          // optimiser steps cap of the configuration, shared by its nets (0: none)
  std::uint64_t seed = 0;     // init, noise, t and shuffling
  ThresholdConfig threshold;  // FAIL-Detect band

  // Every problem.
  std::vector<std::string> problems() const;
};
// JSON of the config.
nlohmann::json to_json(const LogpZOConfig& c);
// Parses over `base`; throws listing unknown keys and bad values.
LogpZOConfig logpzo_config_from_json(const nlohmann::json& j, LogpZOConfig base);

namespace detail {
struct MlpBox;  // libtorch MLP (src/baselines)
}

// LogpZO behind FailureScorer.
class LogpZOScorer : public FailureScorer {
 public:
  // An unfitted scorer (throws on an invalid config).
  explicit LogpZOScorer(const LogpZOConfig& cfg);
  // The settings.
  const LogpZOConfig& settings() const { return cfg_; }
  // ||O + v(O, 0)||^2 of one embedding (D,) under the success (failed = false) or failure net.
  double logpzo(const float* x, bool failed) const;
  // Final-epoch mean flow-matching loss of the success / failure net.
  double final_loss(bool failed) const { return final_loss_[failed ? 1 : 0]; }

  std::string method() const override { return "logpzo"; }
  nlohmann::json config() const override;
  std::vector<std::string> required_streams() const override { return {cfg_.stream}; }
  void fit(const RolloutSet& set, const std::vector<std::size_t>& train) override;
  bool fitted() const override { return net_[0] != nullptr; }
  std::int64_t optimizer_steps() const override { return steps_; }
  std::vector<double> step_scores(const RolloutFeatures& r) const override;

 protected:
  const ThresholdConfig& threshold_config() const override { return cfg_.threshold; }
  void save_state(nlohmann::json& state, std::map<std::string, io::StTensor>& arrays) const override;
  void load_state(const nlohmann::json& state, const io::Safetensors& arrays, const std::string& where) override;

 private:
  std::int64_t steps_ = 0;  // of the last fit
  LogpZOConfig cfg_;
  int dim_ = 0;
  std::vector<float> mean_, scale_;               // (D,) standardisation
  std::shared_ptr<detail::MlpBox> net_[2];        // success, failure
  double final_loss_[2] = {0.0, 0.0};
};

}  // namespace guard::baselines
