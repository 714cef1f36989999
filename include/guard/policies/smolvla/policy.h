// The whole SmolVLA policy: VLM prefix + action expert + normalisation, the
// config that LeRobot's config.json describes, and action generation
// (prefix pass, then K Euler steps of the expert through guard::sample_flow).
#pragma once

#include <ATen/core/Tensor.h>

#include <cstdint>
#include <map>
#include <memory>
#include <string>
#include <utility>
#include <vector>

#include "guard/core/kv_cache.h"
#include "guard/policies/smolvla/expert.h"
#include "guard/policies/smolvla/normalizer.h"
#include "guard/policies/smolvla/vlm.h"

namespace guard {
namespace smolvla {

// Everything that fixes a SmolVLA model (defaults: lerobot/smolvla_base with 2 cameras).
struct SmolVLAConfig {
  PrefixConfig prefix;                  // vision, text, cameras, max_state_dim
  ExpertConfig expert;                  // action expert (n_layers = prefix.text.n_layers)
  std::int64_t num_steps = 10;          // K Euler steps
  std::int64_t n_action_steps = 50;     // actions executed per chunk
  std::int64_t tokenizer_max_length = 48;  // language tokens (right-padded)
  std::int64_t state_dim = 6;           // real state size (<= max_state_dim)
  std::int64_t action_dim = 6;          // real action size (<= expert.max_action_dim)
  std::vector<std::string> camera_keys{"observation.images.camera1", "observation.images.camera2"};
  std::string state_key = "observation.state";
  std::string action_key = "action";
  NormMode state_norm = NormMode::kMeanStd;
  NormMode action_norm = NormMode::kMeanStd;

  // The real SmolVLA dimensions with `n_cameras` cameras.
  static SmolVLAConfig smolvla_base(std::int64_t n_cameras = 2);
  // A tiny model for tests and the simulated benchmark's small policy.
  static SmolVLAConfig tiny();
  // Every problem, including consistency between prefix and expert.
  std::vector<std::string> problems() const;
  // Throws std::invalid_argument listing every problem.
  void validate() const;
};

// A SmolVLA policy (fixed model; holds no per-episode state).
class SmolVLA {
 public:
  // Random weights from `seed` (prefix and expert drawn from seed and seed + 1).
  explicit SmolVLA(const SmolVLAConfig& config, std::uint64_t seed = 0);
  ~SmolVLA();
  SmolVLA(const SmolVLA&) = delete;
  SmolVLA& operator=(const SmolVLA&) = delete;

  // The configuration.
  const SmolVLAConfig& config() const;
  // The VLM prefix model.
  VlmPrefix& prefix();
  // The action expert (GUARD's FlowActionHead).
  ActionExpert& expert();
  // The normalisation statistics (identity until set or loaded).
  Normalizer& normalizer();
  const Normalizer& normalizer() const;

  // Runs the prefix: the KV cache with modality labels, hidden states, pooled state.
  PrefixOutput encode(const PrefixInputs& inputs);
  // Samples a normalised, padded chunk (B, H, A) from noise (B, H, A) under cache.
  at::Tensor sample(const KVCache& cache, const at::Tensor& noise);
  // Unnormalised actions (B, H, action_dim) of a normalised padded chunk.
  at::Tensor unnormalize_actions(const at::Tensor& chunk) const;
  // Normalised, zero-padded state (B, max_state_dim) of raw state (B, state_dim).
  at::Tensor normalize_state(const at::Tensor& state) const;

  // Every parameter by its LeRobot key (prefix first, then expert).
  std::vector<std::pair<std::string, at::Tensor>> named_parameters() const;
  // Total number of scalar parameters.
  std::int64_t parameter_count() const;
  // Sets requires_grad on every parameter.
  void set_trainable(bool trainable);

 private:
  SmolVLAConfig config_;
  std::unique_ptr<VlmPrefix> prefix_;
  std::unique_ptr<ActionExpert> expert_;
  Normalizer normalizer_;
};

}  // namespace smolvla
}  // namespace guard
