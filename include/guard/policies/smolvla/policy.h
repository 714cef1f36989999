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
#include "guard/policies/smolvla/config.h"
#include "guard/policies/smolvla/expert.h"
#include "guard/policies/smolvla/normalizer.h"
#include "guard/policies/smolvla/vlm.h"

namespace guard {
namespace smolvla {

// SmolVLAConfig is in config.h (torch-free).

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
