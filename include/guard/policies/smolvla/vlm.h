// The SmolVLA VLM prefix: SigLIP-style vision tower, pixel-shuffle connector,
// Llama text layers truncated to num_vlm_layers, and the state projection. It
// turns (images, language tokens, state) into the prefix KV cache that the
// action expert reads, labelling every position with its modality.
//
// Prefix layout: [camera 0 tokens | ... | camera C-1 tokens | language tokens | state token].
// Image and language tokens attend to each other bidirectionally and never to
// the state token; the state token attends to every valid position; padding
// (missing cameras, language padding) is neither attended to nor attending.
// Position ids are cumsum(valid) - 1. Dimension letters: B batch, C cameras,
// S image side, T tokens per camera, L language tokens, N = C*T + L + 1, E VLM width.
#pragma once

#include <ATen/core/Tensor.h>

#include <cstdint>
#include <memory>
#include <string>
#include <utility>
#include <vector>

#include "guard/core/kv_cache.h"
#include "guard/policies/smolvla/config.h"

namespace torch {
namespace nn {
class Module;
}  // namespace nn
}  // namespace torch

namespace guard {
namespace smolvla {

// VisionConfig, TextConfig and PrefixConfig are in config.h (torch-free).

// Inputs of one prefix pass (already preprocessed and normalised).
struct PrefixInputs {
  at::Tensor images;                  // (B, C, 3, S, S) float in [-1, 1]
  std::vector<bool> camera_present;   // (C); absent cameras become padding (empty: all present)
  at::Tensor tokens;                  // (B, L) int64 token ids
  at::Tensor token_mask;              // (B, L) bool, true = real token (rows must agree)
  at::Tensor state;                   // (B, max_state_dim) normalised, zero-padded
};

// The prefix embeddings entering the text layers (for the embedding-saliency baseline).
struct PrefixEmbedding {
  at::Tensor embeddings;              // (B, N, E): image tokens * sqrt(E), language * sqrt(E), state_proj(state)
  std::vector<TokenKind> kinds;       // (N)
};

// Outputs of one prefix pass.
struct PrefixOutput {
  KVCache cache;                      // text_layers x (B, Hkv, N, D), keys post-RoPE
  at::Tensor hidden;                  // (B, N, E) final text norm of the last kept layer
  at::Tensor pooled;                  // (B, E) mean of hidden over the valid positions
};

// The VLM prefix model. Parameters are float32, named by their LeRobot keys,
// frozen unless set_trainable(true).
class VlmPrefix {
 public:
  // Builds the model with random weights drawn from `seed` (see ActionExpert).
  explicit VlmPrefix(const PrefixConfig& config, std::uint64_t seed = 0);
  ~VlmPrefix();
  VlmPrefix(const VlmPrefix&) = delete;
  VlmPrefix& operator=(const VlmPrefix&) = delete;

  // The configuration the model was built with.
  const PrefixConfig& config() const;

  // Image tokens (B, C*T, E) of images (B, C, 3, S, S), already scaled by sqrt(E).
  at::Tensor embed_images(const at::Tensor& images);
  // The prefix embeddings and per-position labels. Throws on misshapen inputs.
  PrefixEmbedding embed(const PrefixInputs& inputs);
  // Runs the text layers over given embeddings (differentiable with respect to them).
  PrefixOutput run(const PrefixEmbedding& embedding);
  // embed() then run().
  PrefixOutput forward(const PrefixInputs& inputs);

  // The boolean attention mask (N, N) of a layout (true: row may attend column).
  static at::Tensor attention_mask(const std::vector<TokenKind>& kinds);
  // The position ids (N) of a layout: cumsum(valid) - 1.
  static at::Tensor position_ids(const std::vector<TokenKind>& kinds);

  // Parameters keyed by their full LeRobot names ("model.vlm_with_expert.vlm.model...",
  // "model.state_proj.weight"), in a fixed order.
  std::vector<std::pair<std::string, at::Tensor>> named_parameters() const;
  // Total number of scalar parameters.
  std::int64_t parameter_count() const;
  // Sets requires_grad on every parameter.
  void set_trainable(bool trainable);
  // The underlying torch module.
  torch::nn::Module& module();

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

}  // namespace smolvla
}  // namespace guard
