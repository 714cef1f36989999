// Saliency over the token-indexed KV cache (paper section 3.2, eq. 2):
// g_i = || d Phi(A) / d z_i ||_2 with Phi(A) = ||vec(A)||_2 and z_i the keys
// and values of position i in every layer and head. A is the executed action:
// the head's executed_action_dim() leading dimensions, never the padding.
#pragma once

#include <ATen/core/Tensor.h>

#include <vector>

#include "guard/core/action_head.h"
#include "guard/probe/warnings.h"

namespace guard {

// One action generation with its saliency backward pass.
struct SaliencyPass {
  at::Tensor actions;   // (1, H, A) the sampled chunk A_t (detached); equal to plain sampling
  at::Tensor saliency;  // (N) g_i, float32; 0 at padding positions
  int grad_steps = 0;   // Euler steps the gradient went through
  // dPhi/dkeys and dPhi/dvalues per layer, (1, H_kv, N, D) each, non-finite
  // entries zeroed; empty when the chunk does not depend on the cache. They
  // let another target (e.g. the token embeddings) get its saliency by the
  // chain rule without re-running the flow chain.
  std::vector<at::Tensor> grad_keys, grad_values;
};

// Samples A_t from noise (1, H, A) in n_steps Euler steps, recording autograd
// history for the last grad_steps steps only (grad_steps = n_steps: the full
// chain), and back-propagates Phi(A_t) to every cache entry. No parameter
// gradient is accumulated. Non-finite gradient entries are set to 0 and
// counted in warnings (which may be null).
SaliencyPass saliency_pass(FlowActionHead& head, const KVCache& cache, const at::Tensor& noise,
                           int n_steps, int grad_steps, ProbeWarnings* warnings);

// g_i from per-layer gradients of the keys and values, each (1, H_kv, N, D):
// the L2 norm over layers, heads, both tensors and D at each position -> (N).
at::Tensor position_saliency(const std::vector<at::Tensor>& grad_keys,
                             const std::vector<at::Tensor>& grad_values);

}  // namespace guard
