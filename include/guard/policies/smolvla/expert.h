// The SmolVLA action expert: a width-reduced Llama stack that reads the VLM
// prefix KV cache (interleaved self- and cross-attention layers) and returns
// the flow-matching velocity of an action chunk. It is GUARD's
// FlowActionHead for SmolVLA (paper section 3.1; facts in
// shared/notes/smolvla_pi0.md).
//
// Dimension letters: B batch, H chunk (action tokens), A max_action_dim,
// W expert width, N cache positions, Hq query heads, Hkv KV heads, D head dim.
#pragma once

#include <ATen/core/Tensor.h>

#include <cstdint>
#include <memory>
#include <string>
#include <utility>
#include <vector>

#include "guard/core/action_head.h"
#include "guard/core/kv_cache.h"
#include "guard/policies/smolvla/config.h"

namespace torch {
namespace nn {
class Module;
}  // namespace nn
}  // namespace torch

namespace guard {
namespace smolvla {

// ExpertConfig is in config.h (torch-free).

// Outputs of one expert pass.
struct ExpertOutput {
  at::Tensor velocity;      // (B, H, A)  v(x_t, t | cache)
  at::Tensor pre_velocity;  // (B, H, W)  final-norm hidden state at the action positions, the input of action_out_proj
};

// The action expert with its suffix modules (action_in_proj, action_time_mlp_in/out,
// action_out_proj). Parameters are float32, named by their LeRobot keys, and
// frozen (requires_grad false) unless set_trainable(true) is called.
class ActionExpert : public FlowActionHead {
 public:
  // Builds the expert with random weights drawn from `seed` (Linear weights and
  // biases uniform in +-1/sqrt(fan_in), norm weights 1). Throws on an invalid config.
  explicit ActionExpert(const ExpertConfig& config, std::uint64_t seed = 0);
  ~ActionExpert() override;
  ActionExpert(const ActionExpert&) = delete;
  ActionExpert& operator=(const ActionExpert&) = delete;

  // FlowActionHead: the velocity (B, H, A) for x_t (B, H, A), t (B) under the
  // cache (L = n_layers layers of (B, Hkv, N, D)); fills tap->probs (B, Hq, H, N)
  // with the last cross-attention layer's probabilities (the last layer's,
  // prefix columns only, when the config has no cross-attention layer).
  at::Tensor velocity(const at::Tensor& x_t, const at::Tensor& t, const KVCache& cache,
                      AttentionTap* tap) override;
  // The velocity together with the pre-velocity features; same contract as velocity().
  ExpertOutput forward(const at::Tensor& x_t, const at::Tensor& t, const KVCache& cache,
                       AttentionTap* tap = nullptr);

  std::int64_t chunk_size() const override;
  std::int64_t action_dim() const override;
  std::int64_t executed_action_dim() const override;

  // The configuration the expert was built with.
  const ExpertConfig& config() const;

  // Parameters keyed by their full LeRobot checkpoint names
  // ("model.vlm_with_expert.lm_expert.layers.0.self_attn.q_proj.weight",
  // "model.action_in_proj.bias", ...), in a fixed order.
  std::vector<std::pair<std::string, at::Tensor>> named_parameters() const;
  // All parameter tensors (same order as named_parameters()).
  std::vector<at::Tensor> parameters() const;
  // Total number of scalar parameters.
  std::int64_t parameter_count() const;
  // Sets requires_grad on every parameter (true for training, false for GUARD).
  void set_trainable(bool trainable);
  // The underlying torch module (for optimisers, device moves, train/eval modes).
  torch::nn::Module& module();

  // The sinusoidal time embedding (B, W) of t (B), computed in float64 and returned as float32.
  static at::Tensor time_embedding(const at::Tensor& t, std::int64_t width, double min_period,
                                   double max_period);

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

// Rotate-half RoPE of x (..., S, D) at integer positions (S), in float32.
at::Tensor apply_rope(const at::Tensor& x, const at::Tensor& positions, double base);

}  // namespace smolvla
}  // namespace guard
