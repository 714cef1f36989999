// STAC and STAC-single (Agia et al. 2024, "Sentinel"): temporal consistency of
// consecutive action-chunk predictions. At call t, with execution horizon k, the
// overlapping parts prev = a_{t-1}[k:H] and curr = a_t[0:H-k] (selected action dims,
// gripper dropped by default) are compared:
//   STAC:        MMD^2 (biased V-statistic, RBF kernel exp(-gamma ||x - y||^2), gamma by the
//                median heuristic 1/(2 median ||x - y||^2) or 1/D) between the B flattened samples;
//   STAC-single: mean over overlap steps of ||prev_h - curr_h||_2 of one chunk (the executed one).
// The first call has no predecessor (r_0 = 0). Temporal aggregation: cumulative sum
// (Sentinel), running mean or raw (SAFE's choice); threshold: the 0.95 quantile of
// per-episode max aggregated score on successful calibration rollouts.
#pragma once

#include <cstdint>
#include <string>
#include <vector>

#include "guard/baselines/failure_scorer.h"

namespace guard::baselines {

// Median-heuristic gamma = 1/(2 median ||x - y||^2) over all distinct pairs of the pooled
// rows of X (n, D) and Y (m, D); 1/D when that median is 0.
double median_heuristic_gamma(const std::vector<float>& X, const std::vector<float>& Y, int D);
// Biased MMD^2 = mean k(X,X) + mean k(Y,Y) - 2 mean k(X,Y) with k = exp(-gamma ||x - y||^2).
double mmd2_rbf(const std::vector<float>& X, const std::vector<float>& Y, int D, double gamma);

// Which consistency score.
enum class StacVariant { kMmd, kSingle };

// Settings.
struct StacConfig {
  StacVariant variant = StacVariant::kMmd;   // STAC or STAC-single
  std::string samples_stream = streams::kActionSamples;   // (T, B, H, A) for STAC
  std::string single_stream = streams::kExecutedChunk;    // (T, H, A) for STAC-single
  int execution_horizon = 0;     // k: actions executed per call; 0 = H/2 (must be < H)
  std::vector<int> action_dims;  // dims compared; empty = all but the last (gripper)
  bool median_heuristic = true;  // gamma by the median heuristic; false: 1/D
  Aggregation aggregation = Aggregation::kCumsum;  // Sentinel: cumsum; SAFE: raw / running mean
  ThresholdConfig threshold;     // default: max_quantile at 0.95

  StacConfig() { threshold.rule = ThresholdRule::kMaxQuantile; }
  // Every problem.
  std::vector<std::string> problems() const;
};
// JSON of the config.
nlohmann::json to_json(const StacConfig& c);
// Parses over `base`; throws listing unknown keys and bad values.
StacConfig stac_config_from_json(const nlohmann::json& j, StacConfig base);

// STAC / STAC-single behind FailureScorer. fit() only records shapes (no learning).
class StacScorer : public FailureScorer {
 public:
  // An unfitted scorer (throws on an invalid config).
  explicit StacScorer(const StacConfig& cfg);
  // The settings.
  const StacConfig& settings() const { return cfg_; }
  // Raw per-call consistency scores r_t (T,), r_0 = 0.
  std::vector<double> raw_scores(const RolloutFeatures& r) const;

  std::string method() const override { return cfg_.variant == StacVariant::kMmd ? "stac" : "stac_single"; }
  nlohmann::json config() const override;
  std::vector<std::string> required_streams() const override;
  void fit(const RolloutSet& set, const std::vector<std::size_t>& train) override;
  bool fitted() const override { return horizon_ > 0; }
  std::vector<double> step_scores(const RolloutFeatures& r) const override;

 protected:
  const ThresholdConfig& threshold_config() const override { return cfg_.threshold; }
  void save_state(nlohmann::json& state, std::map<std::string, io::StTensor>& arrays) const override;
  void load_state(const nlohmann::json& state, const io::Safetensors& arrays, const std::string& where) override;

 private:
  StacConfig cfg_;
  int horizon_ = 0, action_dim_ = 0, k_ = 0;
  std::vector<int> dims_;
};

}  // namespace guard::baselines
