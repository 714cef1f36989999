// A fitted detector: classifier + normalisation + window + functional conformal
// band, fixed after fitting (const, shareable across threads), with save/load as
// <prefix>.safetensors (weights) + <prefix>.json (everything else).
#pragma once

#include <cstddef>
#include <string>
#include <vector>

#include "guard/detect/alarm.h"
#include "guard/detect/classifier.h"
#include "guard/detect/conformal.h"
#include "guard/detect/feature_layout.h"
#include "guard/detect/normalization.h"
#include "guard/detect/scoring.h"
#include "guard/detect/training.h"
#include "guard/detect/windows.h"

namespace guard {

// The fixed model an online monitor reads (see MonitorState for the per-episode part).
class Detector {
 public:
  // Assembles a detector; throws when the parts disagree (feature counts, window, alpha,
  // unfitted band). horizon: default expected rollout length T for online normalised time.
  Detector(Classifier model, FeatureNormalizer normalizer, WindowConfig window, FeatureLayout layout,
           FunctionalConformalBand band, double alpha, std::size_t horizon);

  // The classifier (eval mode).
  const Classifier& classifier() const { return model_; }
  // The normaliser fitted on the training split.
  const FeatureNormalizer& normalizer() const { return norm_; }
  // (w, n): w is the causal window L; n the windows per episode of the episode score Q.
  const WindowConfig& window() const { return window_; }
  // Where c_t and b_t sit in a feature vector.
  const FeatureLayout& layout() const { return layout_; }
  // The functional conformal band.
  const FunctionalConformalBand& band() const { return band_; }
  // Default miscoverage level.
  double alpha() const { return alpha_; }
  // Default expected rollout length (steps) used by the online monitor's normalised time.
  std::size_t horizon() const { return horizon_; }
  // F.
  int n_features() const { return norm_.n_features(); }

  // Offline scoring of a rollout whose (T, F) features are the stream `stream`
  // (the layout's c_t and b_t columns are those of that stream).
  // Dense causal scores q(t), t = 0..T-1.
  DenseScores dense_scores(const RolloutFeatures& r, const std::string& stream) const;
  // The dense curve with t^0 from the rollout's calibration flags (calibration_flags with layout()).
  ScoreCurve score_curve(const RolloutFeatures& r, const std::string& stream) const;
  // Threshold-free episode score Q (mean over the (w, n) windows).
  double episode_score(const RolloutFeatures& r, const std::string& stream) const;
  // The alarm rule at level alpha (default: alpha()) with the rollout's true length.
  AlarmResult alarm(const RolloutFeatures& r, const std::string& stream, double alpha = -1.0) const;

  // Writes <prefix>.safetensors (F32 weights, guard/io/safetensors.h) and <prefix>.json; throws naming the file.
  void save(const std::string& prefix) const;
  // Reads what save() wrote; every error names the file and the field.
  static Detector load(const std::string& prefix);

 private:
  Classifier model_;
  FeatureNormalizer norm_;
  WindowConfig window_;
  FeatureLayout layout_;
  FunctionalConformalBand band_;
  double alpha_;
  std::size_t horizon_;
};

// What fit_detector did besides training.
struct DetectorFitReport {
  TrainHistory history;                   // training losses and counts
  std::size_t n_calibration_successes = 0;  // successful calibration rollouts used for the band
  std::size_t n_calibration_failures_ignored = 0;  // failed rollouts in calib_indices (not used)
};

// Trains the classifier on the stream `stream` of train_indices (targets use layout.lse_index),
// scores the successful rollouts among calib_indices densely and fits the band on them. Throws on
// an empty split or fewer than 2 successful calibration rollouts.
Detector fit_detector(const RolloutSet& set, const std::vector<std::size_t>& train_indices,
                      const std::vector<std::size_t>& calib_indices, const std::string& stream,
                      const ClassifierConfig& model_cfg, const TrainConfig& train_cfg,
                      const ConformalConfig& conformal_cfg, double alpha, const FeatureLayout& layout = {},
                      DetectorFitReport* report = nullptr);

}  // namespace guard
