// SAFE (Gu et al. 2025): failure scores from the policy's last-layer features.
// Input: "pre_velocity" (T, K, H, W), mean-pooled over the chunk horizon H (or (T, K, W)
// when the recorder already took that mean, as guard rollout does), then over the K flow steps with one of {first, last, mean, first_last (concat)}.
//   SAFE-MLP:  p_t = sigmoid(Linear(256)-ReLU-Linear(1)(x_t)); s_t = sum_{tau<=t} p_tau;
//              loss per step +s_t on successes, -s_t on failures.
//   SAFE-LSTM: 1-layer LSTM(256) over the causal prefix -> Linear -> sigmoid = s_t;
//              loss per step BCE(s_t, 1 - success).
// Both: masked mean per rollout, class weights w_f = N/(N_f+1), w_s = N/(N_s+1), plus
// lambda * sum ||W||^2 over non-bias weights; Adam with constant lr, the last epoch kept.
#pragma once

#include <cstdint>
#include <memory>
#include <string>
#include <utility>
#include <vector>

#include "guard/baselines/failure_scorer.h"

namespace guard::baselines {

// How the K flow steps are pooled (after the mean over the horizon).
enum class FlowPooling { kFirst, kLast, kMean, kFirstLast };
// "first" | "last" | "mean" | "first_last".
FlowPooling parse_flow_pooling(const std::string& name);
// The name accepted by parse_flow_pooling.
std::string to_string(FlowPooling p);

// Pools one step of pre-velocity features (K, H, W) to (W,) or (2W,) for first_last.
std::vector<float> pool_pre_velocity(const float* x, int K, int H, int W, FlowPooling pooling);

// SAFE variant.
enum class SafeModel { kMlp, kLstm };

// Settings (defaults: the published ones).
struct SafeConfig {
  SafeModel model = SafeModel::kLstm;     // MLP or LSTM
  std::string stream = streams::kPreVelocity;  // (T, K, H, W) or (T, K, W) (horizon already pooled)
  FlowPooling pooling = FlowPooling::kMean;    // grid {first, last, mean, first_last}
  int hidden = 256;          // MLP hidden width / LSTM hidden size
  double lr = 1e-3;          // Adam, constant; grid {1e-4, 3e-4, 1e-3}
  double lambda = 1e-2;      // L2 weight on non-bias weights; grid {1e-3, 1e-2, 1e-1, 1}
  int epochs = 1000;         // published 1000 (may be capped for budget; the last epoch is kept)
  int batch_size = 512;      // rollouts per mini-batch
  int max_steps = 0;         // optimiser steps cap (0: none); the protocol's equal budget
  std::uint64_t seed = 0;    // init and shuffling (published: 3 seeds)
  ThresholdConfig threshold; // FAIL-Detect band (SAFE's functional CP)

  // Every problem.
  std::vector<std::string> problems() const;
};
// JSON of the config.
nlohmann::json to_json(const SafeConfig& c);
// Parses over `base`; throws listing unknown keys and bad values.
SafeConfig safe_config_from_json(const nlohmann::json& j, SafeConfig base);

// Groups of rollouts for SAFE's padded training batches: `sorted_lengths` ascending, split into
// at most `max_groups` consecutive groups [begin, end) minimising the padded work
// sum over groups of (size + step_overhead_rows) * longest, where step_overhead_rows prices the
// fixed cost of one more recurrent step in rows. Exact (dynamic programming).
std::vector<std::pair<std::int64_t, std::int64_t>> length_groups(const std::vector<std::int64_t>& sorted_lengths,
                                                                 std::int64_t step_overhead_rows, int max_groups = 6);
// The LSTM's fixed cost of one more time step, in rows (chosen: ~30 autograd ops of ~10 us
// per step against ~2 ms of hidden-256 GEMMs for ~90 rows).
inline constexpr std::int64_t kLstmStepOverheadRows = 16;

namespace detail {
struct SafeNetBox;  // libtorch module (src/baselines)
}

// SAFE-MLP / SAFE-LSTM behind FailureScorer.
class SafeScorer : public FailureScorer {
 public:
  // An unfitted scorer (throws on an invalid config).
  explicit SafeScorer(const SafeConfig& cfg);
  // The settings.
  const SafeConfig& settings() const { return cfg_; }
  // Mean training loss of each epoch (filled by fit).
  const std::vector<double>& loss_history() const { return losses_; }

  std::string method() const override;
  nlohmann::json config() const override;
  std::vector<std::string> required_streams() const override { return {cfg_.stream}; }
  void fit(const RolloutSet& set, const std::vector<std::size_t>& train) override;
  bool fitted() const override { return net_ != nullptr; }
  std::int64_t optimizer_steps() const override { return steps_; }
  std::vector<double> step_scores(const RolloutFeatures& r) const override;

 protected:
  const ThresholdConfig& threshold_config() const override { return cfg_.threshold; }
  void save_state(nlohmann::json& state, std::map<std::string, io::StTensor>& arrays) const override;
  void load_state(const nlohmann::json& state, const io::Safetensors& arrays, const std::string& where) override;

 private:
  std::int64_t steps_ = 0;  // of the last fit
  // Pooled features (T, D_in) of a rollout.
  std::vector<float> pooled(const RolloutFeatures& r, std::size_t* T) const;
  void make_net();
  SafeConfig cfg_;
  int in_dim_ = 0;
  std::vector<std::int64_t> step_shape_;
  std::shared_ptr<detail::SafeNetBox> net_;
  std::vector<double> losses_;
};

}  // namespace guard::baselines
