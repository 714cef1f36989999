// The interface GUARD needs from a flow-matching action head: a velocity
// field conditioned on a KV cache, differentiable with respect to the cache.
#pragma once

#include <ATen/core/Tensor.h>

#include <cstdint>

#include "guard/core/kv_cache.h"

namespace guard {

// Optional output of a velocity call: the final attention layer's
// probabilities from the action queries to the cache positions, already
// normalised over the N cache positions.
struct AttentionTap {
  at::Tensor probs;  // (B, heads, Q, N), filled by the head
};

class FlowActionHead {
 public:
  virtual ~FlowActionHead() = default;

  // Returns the velocity v(x_t, t | cache), (B, H, A), for x_t (B, H, A) and
  // t (B). Differentiable with respect to the cache tensors; tap may be null.
  // Heads used by GUARD keep their parameters frozen (requires_grad false) so
  // saliency backward passes build no parameter gradients.
  virtual at::Tensor velocity(const at::Tensor& x_t, const at::Tensor& t, const KVCache& cache,
                              AttentionTap* tap) = 0;

  // Number of actions in a chunk (H).
  virtual std::int64_t chunk_size() const = 0;
  // Action dimension the head works in (A; padded dimension for SmolVLA).
  virtual std::int64_t action_dim() const = 0;
  // The leading dimensions of each action the policy executes (its output
  // features); the remaining action_dim() - executed_action_dim() are padding
  // the policy never sends to the robot. GUARD's saliency target Phi and its
  // probe responses are measured on these dimensions only.
  virtual std::int64_t executed_action_dim() const { return action_dim(); }
};

// The executed part x[..., :executed_action_dim()] of an action tensor of the head.
at::Tensor executed_actions(const FlowActionHead& head, const at::Tensor& x);

}  // namespace guard
