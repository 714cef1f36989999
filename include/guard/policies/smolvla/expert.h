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

namespace torch {
namespace nn {
class Module;
}  // namespace nn
}  // namespace torch

namespace guard {
namespace smolvla {

// Dimensions of the action expert. Defaults are lerobot/smolvla_base's.
struct ExpertConfig {
  std::int64_t n_layers = 16;               // expert layers; layer i reads cache layer i
  std::int64_t width = 720;                 // W = 0.75 x the VLM width 960
  std::int64_t n_heads = 15;                // Hq query heads
  std::int64_t n_kv_heads = 5;              // Hkv key/value heads (expert and VLM cache alike)
  std::int64_t head_dim = 64;               // D
  std::int64_t mlp_dim = 2048;              // SiLU-gated MLP hidden width
  std::int64_t self_attn_every_n_layers = 2;  // layer i is self-attention when i % n == 0, else cross
  std::int64_t chunk_size = 50;             // H action tokens per chunk
  std::int64_t max_action_dim = 32;         // A (actions zero-padded to this)
  std::int64_t executed_action_dim = 0;     // leading dims the policy executes, 1..A (0 = all A; SmolVLA sets its action_dim)
  double rms_norm_eps = 1e-5;               // RMSNorm epsilon (SmolLM2's; UNCERTAIN in the notes)
  double rope_base = 10000.0;               // RoPE max wavelength
  double min_period = 4e-3;                 // sinusoidal time embedding, smallest period
  double max_period = 4.0;                  // sinusoidal time embedding, largest period

  // True when expert layer `layer` is a self-attention layer.
  bool is_self_attn_layer(std::int64_t layer) const;
  // Every problem with the values (empty when valid).
  std::vector<std::string> problems() const;
  // Throws std::invalid_argument listing every problem.
  void validate() const;
};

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
