// The one interface every competing runtime failure detector implements, so the
// evaluation treats SAFE, the embedding detectors, LogpZO, FIPER, STAC and GUARD alike:
//
//   auto m = guard::baselines::make_scorer("knn_cosine", {{"k", 5}});
//   m->fit(set, train_idx);                  // training split (seen tasks)
//   m->calibrate(set, calib_idx);            // its own threshold, on successful rollouts
//   std::vector<double> s = m->step_scores(rollout);   // (T,) causal: s_t uses steps <= t
//   double q = m->episode_score(rollout);    // threshold-free, for ROC-AUC
//   guard::AlarmResult a = m->alarm(rollout);           // first step above the threshold
//   m->save("out/knn");  auto m2 = guard::baselines::load_scorer("out/knn");
//
// A scorer is fixed after fit/calibrate: its const methods may be called from several threads.
#pragma once

#include <cstddef>
#include <cstdint>
#include <functional>
#include <map>
#include <memory>
#include <nlohmann/json.hpp>
#include <string>
#include <vector>

#include "guard/baselines/thresholds.h"
#include "guard/core/rollout_features.h"
#include "guard/detect/alarm.h"
#include "guard/io/safetensors.h"

namespace guard::baselines {

// The rollout type every scorer reads (guard/core/rollout_features.h), under its old names too.
using guard::FeatureStream;
using guard::require_streams;
using guard::RolloutFeatures;
using guard::RolloutSet;
namespace streams = guard::streams;

// Which online threshold a method calibrates.
enum class ThresholdRule {
  kModulationBand,  // FAIL-Detect functional conformal band over t (SAFE and what SAFE evaluates)
  kMaxQuantile,     // constant: q-quantile of per-episode max s_t (STAC; FIPER per score)
  kMethod,          // the method's own rule (FIPER's AND of two quantiles, GUARD's band)
};

// "modulation_band" | "max_quantile" | "method".
ThresholdRule parse_threshold_rule(const std::string& name);
// The name accepted by parse_threshold_rule.
std::string to_string(ThresholdRule rule);

// Threshold settings; each method's config sets the default its paper uses.
struct ThresholdConfig {
  ThresholdRule rule = ThresholdRule::kModulationBand;  // see ThresholdRule
  ModulationBandConfig band;                            // for kModulationBand
  double quantile = 0.95;                               // for kMaxQuantile (and FIPER), in (0,1]

  // Every problem.
  std::vector<std::string> problems() const;
};
// JSON form {"rule", "alpha", "mean_fraction", "seed", "quantile"}.
nlohmann::json to_json(const ThresholdConfig& c);
// Parses what to_json wrote over `base` (missing keys keep base); throws on unknown keys.
ThresholdConfig threshold_from_json(const nlohmann::json& j, ThresholdConfig base);

// Base class of all methods.
class FailureScorer {
 public:
  virtual ~FailureScorer() = default;

  // Method name as accepted by make_scorer ("knn_cosine", "safe_lstm", ...).
  virtual std::string method() const = 0;
  // The hyper-parameters (what make_scorer accepts; includes "threshold").
  virtual nlohmann::json config() const = 0;
  // Streams the method reads.
  virtual std::vector<std::string> required_streams() const = 0;
  // Fits on set.rollouts[train] (throws on missing streams, an empty split, or a class the
  // method needs being absent). Resets any previous calibration.
  virtual void fit(const RolloutSet& set, const std::vector<std::size_t>& train) = 0;
  // True after fit (or load).
  virtual bool fitted() const = 0;
  // Parameter updates (optimiser steps) the last fit took: the training budget a search
  // spends on this configuration (0 for methods that fit without gradient steps, or after load).
  virtual std::int64_t optimizer_steps() const { return 0; }
  // Causal per-step scores (T,): s_t depends only on steps 0..t. Throws when not fitted.
  virtual std::vector<double> step_scores(const RolloutFeatures& r) const = 0;
  // Threshold-free episode score for ROC-AUC: max_t s_t unless the method says otherwise.
  virtual double episode_score(const RolloutFeatures& r) const;

  // Calibrates the online threshold on the *successful* rollouts among set.rollouts[calib]
  // (failures are ignored and counted). Throws when fewer than 2 successes remain.
  virtual void calibrate(const RolloutSet& set, const std::vector<std::size_t>& calib);
  // True after calibrate (or load of a calibrated scorer).
  virtual bool calibrated() const;
  // Threshold at step t (NaN when not calibrated).
  virtual double threshold(std::size_t t) const;
  // First step t >= first with s_t > threshold(t); d = (t+1)/T, 1 when none. `first` is the
  // protocol's earliest alarm step, the same for every method (GUARD cannot alarm before the
  // end of its calibration window). Throws when not calibrated.
  virtual AlarmResult alarm(const RolloutFeatures& r, std::size_t first) const;
  AlarmResult alarm(const RolloutFeatures& r) const { return alarm(r, 0); }
  // Failed rollouts that calibrate() skipped.
  std::size_t n_calibration_failures_ignored() const { return n_calib_failures_; }

  // Writes <prefix>.json (method, config, state) and <prefix>.safetensors (arrays).
  virtual void save(const std::string& prefix) const;

 protected:
  // The threshold settings (part of every config).
  virtual const ThresholdConfig& threshold_config() const = 0;
  // Scalar state into `state`, arrays into `arrays` (names unique within the method).
  virtual void save_state(nlohmann::json& state, std::map<std::string, io::StTensor>& arrays) const = 0;
  // Inverse of save_state; `where` names the files for error messages.
  virtual void load_state(const nlohmann::json& state, const io::Safetensors& arrays, const std::string& where) = 0;
  // Clears calibration (called by fit()).
  void reset_calibration();

  ModulationBand band_;        // kModulationBand
  double tau_ = 0.0;           // kMaxQuantile
  bool calibrated_ = false;
  std::size_t n_calib_failures_ = 0;

  friend std::unique_ptr<FailureScorer> load_scorer(const std::string& prefix);
};


// Names of every detector make_scorer knows, in the order of the paper's tables.
std::vector<std::string> scorer_methods();
// The reference rows that know only time or nothing ("chance", "length"; reference_scorers.h),
// which make_scorer also builds.
std::vector<std::string> reference_methods();
// True for the baselines that train by optimiser steps (safe_mlp, safe_lstm, logpzo, fiper):
// the ones the protocol's common optimiser-step budget applies to (besides GUARD).
bool is_learned(const std::string& method);
// A new, unfitted scorer of `method` with `config` merged over its defaults.
// Throws std::invalid_argument naming the method and every problem (unknown key, bad value).
std::unique_ptr<FailureScorer> make_scorer(const std::string& method, const nlohmann::json& config = nlohmann::json::object());
// Reads what FailureScorer::save wrote; errors name the file and the field.
std::unique_ptr<FailureScorer> load_scorer(const std::string& prefix);

// SAFE's headline episode score: max of s_t over t < n_steps (all steps when n_steps >= T or 0).
double episode_score_before(const FailureScorer& scorer, const RolloutFeatures& r, std::size_t n_steps);
// Per task, the shortest rollout length among set.rollouts[indices] (SAFE's task_min_step).
std::map<int, std::size_t> task_min_steps(const RolloutSet& set, const std::vector<std::size_t>& indices);

// ROC-AUC of episode scores and the thresholded metrics of alarms on set.rollouts[indices].
struct ScorerEvaluation {
  double roc_auc = 0.0;                 // failure positive, ties 1/2 (NaN when a class is missing)
  std::vector<double> episode_scores;   // (n,) in `indices` order
  std::vector<AlarmResult> alarms;      // (n,) empty when the scorer is not calibrated
  double tpr = 0.0, tnr = 0.0, balanced_accuracy = 0.0, mean_detection_time = 0.0;  // NaN when uncalibrated
};
// Scores and (when calibrated) alarms every rollout in `indices`; alarms may start at
// first_alarm_step(r) of each rollout when `alarm_from` is given (else at step 0).
ScorerEvaluation evaluate_scorer(const FailureScorer& scorer, const RolloutSet& set,
                                 const std::vector<std::size_t>& indices,
                                 const std::function<std::size_t(const RolloutFeatures&)>& alarm_from = {});

}  // namespace guard::baselines
