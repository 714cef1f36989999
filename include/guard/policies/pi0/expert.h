// The Pi0 action expert (Gemma 300M shape) with the suffix modules, and
// Pi0Head, its FlowActionHead for GUARD.
//
// Suffix [state, a_0 .. a_{H-1}] (S = H + 1 tokens):
//   state token  = state_proj(state)                                   (B, 1, W)
//   action token = action_time_mlp_out(silu(action_time_mlp_in(
//                    [action_in_proj(x_t), temb(t)])))                (B, H, W)
// Expert layer l: RMSNorm -> q, k, v of the suffix (RoPE at positions
// n_valid + 0 .. n_valid + H, n_valid = valid prefix positions), one joint
// softmax over [prefix layer-l K/V (cached, post-RoPE) ; suffix K/V] with the
// block mask: every suffix token sees the valid prefix; the state token sees
// itself; action tokens see the state and every action token (bidirectional).
// Then o_proj, residual, RMSNorm, tanh-GELU gated MLP, residual; final norm;
// v = action_out_proj(last H tokens). Letters: B batch, H chunk, A
// max_action_dim, W expert width, N prefix positions, Hq query heads.
#pragma once

#include <ATen/core/Tensor.h>

#include <cstdint>
#include <memory>
#include <string>
#include <utility>
#include <vector>

#include "guard/core/action_head.h"
#include "guard/core/kv_cache.h"
#include "guard/policies/pi0/config.h"

namespace torch {
namespace nn {
class Module;
}  // namespace nn
}  // namespace torch

namespace guard {
namespace pi0 {

// Outputs of one expert pass.
struct Pi0ExpertOutput {
  at::Tensor velocity;      // (B, H, A)
  at::Tensor pre_velocity;  // (B, H, W) final-norm hidden state at the action tokens (input of action_out_proj)
};

// The expert stack and the suffix projections; float32 parameters under their
// LeRobot keys, frozen unless set_trainable(true). Stateless: the state is an argument.
class Pi0Expert {
 public:
  // Random weights from `seed` (as Pi0Prefix). Throws on an invalid config.
  explicit Pi0Expert(const Pi0Config& config, std::uint64_t seed = 0);
  ~Pi0Expert();
  Pi0Expert(const Pi0Expert&) = delete;
  Pi0Expert& operator=(const Pi0Expert&) = delete;

  const Pi0Config& config() const;

  // The velocity for x_t (B, H, A), t (B), the normalised padded state
  // (B or 1, max_state_dim) under the cache (text.n_layers x (B or 1, Hkv, N, D)).
  // When tap is not null, tap->probs (B, Hq, H, N) gets the final layer's
  // attention from the action queries to the prefix positions, renormalised
  // over the prefix (the joint softmax also covers the suffix).
  Pi0ExpertOutput forward(const at::Tensor& x_t, const at::Tensor& t, const at::Tensor& state, const KVCache& cache,
                          AttentionTap* tap = nullptr);

  // The suffix attention mask (H+1, N+H+1) for a prefix validity mask valid (N) bool.
  static at::Tensor suffix_mask(const at::Tensor& valid, std::int64_t chunk_size);

  std::vector<std::pair<std::string, at::Tensor>> named_parameters() const;
  std::int64_t parameter_count() const;
  void set_trainable(bool trainable);
  torch::nn::Module& module();

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

// GUARD's view of the expert for one observation: a FlowActionHead bound to
// that observation's state (the state is in the suffix, not in the cache).
// Cheap to make per chunk step; holds a reference to the expert.
class Pi0Head : public FlowActionHead {
 public:
  // state: (1 or B, max_state_dim), normalised and padded.
  Pi0Head(Pi0Expert& expert, at::Tensor state);
  at::Tensor velocity(const at::Tensor& x_t, const at::Tensor& t, const KVCache& cache, AttentionTap* tap) override;
  // velocity() with the pre-velocity features.
  Pi0ExpertOutput forward(const at::Tensor& x_t, const at::Tensor& t, const KVCache& cache, AttentionTap* tap = nullptr);
  std::int64_t chunk_size() const override;
  std::int64_t action_dim() const override;
  // The config's action_dim (the padding beyond it never reaches the robot).
  std::int64_t executed_action_dim() const override;
  const at::Tensor& state() const { return state_; }

 private:
  Pi0Expert& expert_;
  at::Tensor state_;
};

}  // namespace pi0
}  // namespace guard
