// FIPER (Roemer et al. 2025): two scores, each summed over a trailing window and
// thresholded at the q-quantile of per-episode max windowed scores on successful
// calibration rollouts; the alarm fires when BOTH exceed their thresholds.
//   RND-OE: random network distillation on the observation embedding: a frozen target
//     MLP D -> 1024 -> 2048 -> 4096 -> out and a deeper predictor, orthogonal init, zero
//     bias, score ||f(z) - g(z)||_2; predictor trained on successful rollouts only
//     (AdamW, cosine decay, early stopping on held-out successful rollouts).
//   ACE: action-chunk entropy over B sampled chunks' end-effector positions: per chunk
//     step, the B points are binned in a 3-D grid of cell size 0.03 x each axis' range
//     (over the fitting set's predictions), Shannon entropy (bits) of the counts,
//     averaged over the chunk steps.
// Scalar for ROC-AUC (documented choice): s_t = min(RND_w(t)/tau_rnd, ACE_w(t)/tau_ace),
// the AND rule in threshold units, so s_t > 1 exactly when the alarm fires; episode
// score max_t s_t. fit() sets provisional thresholds from the fitting successes so
// scores exist before calibrate(), which replaces them.
#pragma once

#include <array>
#include <cstdint>
#include <memory>
#include <string>
#include <vector>

#include "guard/baselines/failure_scorer.h"

namespace guard::baselines {

// Shannon entropy (bits) of the occupancy of B points (B, 3) in a grid of cells `cell`
// (3,) anchored at `origin` (3,): cell index floor((p - origin)/cell) per axis.
double grid_entropy_bits(const float* points, int B, const std::array<double, 3>& origin,
                         const std::array<double, 3>& cell);
// ACE of one step's samples (B, H, 3): mean over h of grid_entropy_bits of the B points at h.
double action_chunk_entropy(const float* samples, int B, int H, const std::array<double, 3>& origin,
                            const std::array<double, 3>& cell);

// Settings. Published RND widths are the defaults; they may be scaled down for small policies.
struct FiperConfig {
  std::string embedding_stream = streams::kEmbedding;  // (T, D) for RND-OE
  std::string ee_stream = streams::kEeSamples;         // (T, B, H, 3) for ACE
  std::vector<int> target_hidden = {1024, 2048, 4096};           // frozen target MLP
  std::vector<int> predictor_hidden = {1024, 2048, 4096, 4096};  // deeper predictor
  int rnd_out = 512;            // output width (unknown in the paper; chosen)
  double lr = 1e-4;             // AdamW
  double weight_decay = 1e-5;   // AdamW
  int batch_size = 256;
  int max_epochs = 100;         // cosine decay horizon and cap
  int max_steps = 0;            // optimiser steps cap (0: none); shortens the decay horizon to fit
  int patience = 10;            // early stopping on validation successes
  double val_fraction = 0.1;    // successful training rollouts held out for early stopping
  bool standardize = true;      // z-score embeddings with training statistics (chosen)
  double cell_fraction = 0.03;  // ACE cell size as a fraction of each axis' range
  int window = 5;               // trailing-window length w of both sums
  double quantile = 0.95;       // q of both thresholds
  std::uint64_t seed = 0;       // init, split and shuffling

  // Every problem.
  std::vector<std::string> problems() const;
};
// JSON of the config.
nlohmann::json to_json(const FiperConfig& c);
// Parses over `base`; throws listing unknown keys and bad values.
FiperConfig fiper_config_from_json(const nlohmann::json& j, FiperConfig base);

namespace detail {
struct MlpBox;
}

// Windowed per-step FIPER scores of one rollout.
struct FiperScores {
  std::vector<double> rnd;          // (T,) raw RND-OE
  std::vector<double> ace;          // (T,) raw ACE (bits)
  std::vector<double> rnd_window;   // (T,) trailing-window sums
  std::vector<double> ace_window;   // (T,)
};

// FIPER behind FailureScorer (threshold rule: kMethod, the AND of two quantiles).
// step_scores() = min(rnd_window / s_rnd, ace_window / s_ace) with scales s fixed at fit()
// (the quantiles on the fitting successes), so the episode score and its ROC-AUC do not
// change when calibrate() moves the alarm thresholds.
class FiperScorer : public FailureScorer {
 public:
  // An unfitted scorer (throws on an invalid config).
  explicit FiperScorer(const FiperConfig& cfg);
  // The settings.
  const FiperConfig& settings() const { return cfg_; }
  // RND-OE score ||f(z) - g(z)|| of one embedding (D,).
  double rnd_score(const float* x) const;
  // Both raw and windowed scores.
  FiperScores scores(const RolloutFeatures& r) const;
  // (tau_rnd, tau_ace) in use.
  std::pair<double, double> thresholds() const { return {tau_rnd_, tau_ace_}; }
  // (s_rnd, s_ace): the fit-time scales of step_scores().
  std::pair<double, double> score_scales() const { return {score_rnd_, score_ace_}; }
  // ACE grid origin and cell sizes fitted on the training predictions.
  const std::array<double, 3>& ace_cell() const { return cell_; }
  // Validation RND loss per epoch.
  const std::vector<double>& val_history() const { return val_; }

  std::string method() const override { return "fiper"; }
  nlohmann::json config() const override;
  std::vector<std::string> required_streams() const override { return {cfg_.embedding_stream, cfg_.ee_stream}; }
  void fit(const RolloutSet& set, const std::vector<std::size_t>& train) override;
  bool fitted() const override { return target_ != nullptr; }
  std::int64_t optimizer_steps() const override { return steps_; }
  std::vector<double> step_scores(const RolloutFeatures& r) const override;
  void calibrate(const RolloutSet& set, const std::vector<std::size_t>& calib) override;
  // NaN: the AND of two thresholds has no single value on step_scores' scale (see thresholds()).
  double threshold(std::size_t t) const override;
  AlarmResult alarm(const RolloutFeatures& r, std::size_t first) const override;
  using FailureScorer::alarm;

 protected:
  const ThresholdConfig& threshold_config() const override { return thr_; }
  void save_state(nlohmann::json& state, std::map<std::string, io::StTensor>& arrays) const override;
  void load_state(const nlohmann::json& state, const io::Safetensors& arrays, const std::string& where) override;

 private:
  std::int64_t steps_ = 0;  // of the last fit
  void set_thresholds(const RolloutSet& set, const std::vector<std::size_t>& idx);
  FiperConfig cfg_;
  ThresholdConfig thr_;
  int dim_ = 0;
  std::vector<float> mean_, scale_;
  std::shared_ptr<detail::MlpBox> target_, predictor_;
  std::array<double, 3> origin_{}, cell_{};
  double tau_rnd_ = 1.0, tau_ace_ = 1.0;       // alarm thresholds (calibrate() sets them)
  double score_rnd_ = 1.0, score_ace_ = 1.0;   // fit-time scales of the threshold-free score
  std::vector<double> val_;
};

}  // namespace guard::baselines
