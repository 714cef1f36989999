// The whole Pi0 policy: PaliGemma prefix + Gemma action expert + the LeRobot
// normaliser, and action generation (prefix pass once, then K Euler steps of
// the expert through guard::sample_flow, the state in the suffix).
#pragma once

#include <ATen/core/Tensor.h>

#include <cstdint>
#include <memory>
#include <string>
#include <utility>
#include <vector>

#include "guard/core/kv_cache.h"
#include "guard/policies/pi0/config.h"
#include "guard/policies/pi0/expert.h"
#include "guard/policies/pi0/prefix.h"
#include "guard/policies/smolvla/normalizer.h"

namespace guard {
namespace pi0 {

// LeRobot's normaliser (the same processor files for both policies).
using Normalizer = smolvla::Normalizer;

// A Pi0 policy (fixed model; no per-episode state).
class Pi0 {
 public:
  // Random weights: prefix from seed, expert from seed + 1.
  explicit Pi0(const Pi0Config& config, std::uint64_t seed = 0);
  ~Pi0();
  Pi0(const Pi0&) = delete;
  Pi0& operator=(const Pi0&) = delete;

  const Pi0Config& config() const;
  Pi0Prefix& prefix();
  Pi0Expert& expert();
  Normalizer& normalizer();
  const Normalizer& normalizer() const;

  // The prefix pass: KV cache with modality labels, hidden states, pooled state.
  Pi0PrefixOutput encode(const Pi0Inputs& inputs);
  // GUARD's FlowActionHead for one observation's normalised padded state (1 or B, max_state_dim).
  Pi0Head head(const at::Tensor& state);
  // A normalised, padded chunk (B, H, A) from noise (B, H, A) under cache and state.
  at::Tensor sample(const KVCache& cache, const at::Tensor& state, const at::Tensor& noise);
  // Unnormalised actions (B, H, action_dim) of a normalised padded chunk.
  at::Tensor unnormalize_actions(const at::Tensor& chunk) const;
  // Normalised, zero-padded state (B, max_state_dim) of raw state (B, state_dim).
  at::Tensor normalize_state(const at::Tensor& state) const;

  // Every parameter under its canonical LeRobot key (prefix, then expert).
  std::vector<std::pair<std::string, at::Tensor>> named_parameters() const;
  std::int64_t parameter_count() const;
  void set_trainable(bool trainable);

 private:
  Pi0Config config_;
  std::unique_ptr<Pi0Prefix> prefix_;
  std::unique_ptr<Pi0Expert> expert_;
  Normalizer normalizer_;
};

}  // namespace pi0
}  // namespace guard
