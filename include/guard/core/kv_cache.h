// The VLM prefix key/value cache that conditions a flow-matching action head,
// with one modality label per token position (paper eq. 1: Z = [z_1..z_N],
// z_i = (k_i, v_i)).
#pragma once

#include <ATen/core/Tensor.h>

#include <cstdint>
#include <string>
#include <vector>

namespace guard {

// Modality of one cache position. Only kVisual and kLanguage positions are
// ever selected or ablated; kOther (e.g. the robot-state token) and kPadding
// are left untouched, and kPadding is never attended to.
enum class TokenKind : std::int8_t { kVisual = 0, kLanguage = 1, kOther = 2, kPadding = 3 };

// Returns "visual", "language", "other" or "padding".
const char* token_kind_name(TokenKind kind);

// Per-layer keys and values, each [B, H_kv, N, D], float32, and the label of
// each of the N positions (shared by every batch element: GUARD probes one
// observation at a time and batches counterfactual copies of it).
struct KVCache {
  std::vector<at::Tensor> keys;    // L x (B, H_kv, N, D)
  std::vector<at::Tensor> values;  // L x (B, H_kv, N, D)
  std::vector<TokenKind> kinds;    // (N)

  std::int64_t n_layers() const { return static_cast<std::int64_t>(keys.size()); }
  std::int64_t batch() const;
  std::int64_t n_kv_heads() const;
  std::int64_t n_positions() const { return static_cast<std::int64_t>(kinds.size()); }
  std::int64_t head_dim() const;

  // Lists every structural problem (layer counts, ranks, shapes, dtype,
  // labels) and, if check_finite, non-finite entries; empty when valid.
  std::vector<std::string> problems(bool check_finite = true) const;
  // Throws std::invalid_argument naming the first problem when not valid.
  void validate(bool check_finite = true) const;
  // True when every key and value entry is finite.
  bool all_finite() const;

  // Indices of the positions labelled `kind` (the modality set M_m).
  std::vector<std::int64_t> positions(TokenKind kind) const;
  // Bool tensor (N): true where the position may be attended (not padding).
  at::Tensor attend_mask() const;

  // Deep copy.
  KVCache clone() const;
  // Copy whose tensors are detached leaves with requires_grad set (for
  // saliency): gradients flow to them and nowhere else.
  KVCache detached_leaves() const;
  // Copy with the batch dimension repeated n times (requires batch() == 1).
  KVCache repeat_batch(std::int64_t n) const;
  // The whole batch tiled n times: row m * batch() + b holds sample b (any batch; keeps autograd).
  KVCache tile_batch(std::int64_t n) const;
  // Batch element b of every layer, as a cache of batch 1.
  KVCache select_batch(std::int64_t b) const;
};

}  // namespace guard
