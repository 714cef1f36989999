// The Pi0 prefix (PaliGemma): SigLIP vision tower per camera, the
// multi-modal projector (Linear Dv -> E with bias; image tokens not scaled),
// Gemma embeddings (language * sqrt(E)) and the Gemma text layers, turned into
// the per-layer prefix KV cache that the action expert reads, with every
// position labelled (visual / language / padding).
//
// Layout [camera 0 | ... | camera C-1 | language], fully bidirectional among
// valid positions (padding neither attends nor is attended); position ids
// cumsum(valid) - 1; Gemma layers: x + o(attn(RMSNorm(x))), x + mlp(RMSNorm(x)),
// RMSNorm (1 + w) x / rms, tanh-GELU gated MLP, multi-query attention with
// Hkv KV heads, rotate-half RoPE on q and k (keys cached post-RoPE).
// Letters: B batch, C cameras, S image side, T tokens per camera, L language
// slots, N = C*T + L, E text width, Hkv KV heads, D head dim.
#pragma once

#include <ATen/core/Tensor.h>

#include <cstdint>
#include <memory>
#include <string>
#include <utility>
#include <vector>

#include "guard/core/kv_cache.h"
#include "guard/policies/pi0/config.h"

namespace torch {
namespace nn {
class Module;
}  // namespace nn
}  // namespace torch

namespace guard {
namespace pi0 {

// Inputs of one prefix pass (images preprocessed, tokens from Pi0Tokenizer).
struct Pi0Inputs {
  at::Tensor images;                  // (B, C, 3, S, S) float in [-1, 1]
  std::vector<bool> camera_present;   // (C); absent cameras become padding (empty: all present)
  at::Tensor tokens;                  // (B, L) int64
  at::Tensor token_mask;              // (B, L) bool, true = real token (rows must agree)
};

// The prefix embeddings entering the Gemma layers.
struct Pi0PrefixEmbedding {
  at::Tensor embeddings;              // (B, N, E): projector(vision), embed_tokens * sqrt(E)
  std::vector<TokenKind> kinds;       // (N)
};

// Outputs of one prefix pass.
struct Pi0PrefixOutput {
  KVCache cache;                      // text.n_layers x (B, Hkv, N, D), keys post-RoPE
  at::Tensor hidden;                  // (B, N, E) final norm after the last layer
  at::Tensor pooled;                  // (B, E) mean of hidden over the valid positions (baselines' embedding)
};

// The PaliGemma prefix. Parameters are float32 under their LeRobot keys
// ("model.paligemma_with_expert.paligemma.model.vision_tower...."), frozen.
class Pi0Prefix {
 public:
  // Random weights from `seed`: linear weights and biases uniform in
  // +-1/sqrt(fan_in), LayerNorm scales 1 +- 0.2 and shifts +-0.2, Gemma RMSNorm
  // w +- 0.2 (so that a norm bug shows in tests). Throws on an invalid config.
  explicit Pi0Prefix(const Pi0Config& config, std::uint64_t seed = 0);
  ~Pi0Prefix();
  Pi0Prefix(const Pi0Prefix&) = delete;
  Pi0Prefix& operator=(const Pi0Prefix&) = delete;

  const Pi0Config& config() const;
  // Image tokens (B, C*T, E) of images (B, C, 3, S, S).
  at::Tensor embed_images(const at::Tensor& images);
  // The prefix embeddings and labels; throws on misshapen inputs.
  Pi0PrefixEmbedding embed(const Pi0Inputs& inputs);
  // The Gemma layers over given embeddings (differentiable with respect to them).
  Pi0PrefixOutput run(const Pi0PrefixEmbedding& embedding);
  // embed() then run().
  Pi0PrefixOutput forward(const Pi0Inputs& inputs);

  // The attention mask (N, N) of a layout: both positions valid.
  static at::Tensor attention_mask(const std::vector<TokenKind>& kinds);
  // Position ids (N): cumsum(valid) - 1.
  static at::Tensor position_ids(const std::vector<TokenKind>& kinds);

  // Parameters under their canonical LeRobot keys (with the leading "model."), fixed order.
  std::vector<std::pair<std::string, at::Tensor>> named_parameters() const;
  std::int64_t parameter_count() const;
  void set_trainable(bool trainable);
  torch::nn::Module& module();

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

}  // namespace pi0
}  // namespace guard
