// The counterfactual probe (paper section 3.3, eq. 5): one batched velocity
// call, from the same noisy action n~ = (1 - lambda_p) A + lambda_p xi at
// t = lambda_p, under the original and the three ablated caches.
#pragma once

#include <ATen/core/Tensor.h>

#include <vector>

#include "guard/core/action_head.h"

namespace guard {

// Responses are the velocity's executed dimensions a = head.executed_action_dim()
// (the probe input itself is the full padded chunk the head works in).
struct ProbeResponses {
  at::Tensor r_plus;     // (H, a) response under Z
  at::Tensor r_vis;      // (H, a) under Z^-vis
  at::Tensor r_lang;     // (H, a) under Z^-lang
  at::Tensor r_both;     // (H, a) under Z^-both
  at::Tensor attention;  // (heads, Q, N) final-layer attention under Z (from the same call)
  double norm_plus = 0;  // ||r+||_2
  double diff_vis = 0;   // ||r+ - r^-vis||_2
  double diff_lang = 0;  // ||r+ - r^-lang||_2
  double diff_both = 0;  // ||r+ - r^-both||_2
};

// The probe input n~ (1, H, A) from the chunk A (1, H, A) and noise xi (1, H, A).
at::Tensor probe_input(const at::Tensor& actions, const at::Tensor& xi, double lambda_p);

// Runs the probe with the batch-4 cache [Z, Z^-vis, Z^-lang, Z^-both] (see
// counterfactual_batch) in a single velocity call of batch 4, without autograd.
// Throws std::logic_error if the head does not fill the attention tap.
ProbeResponses counterfactual_probe(FlowActionHead& head, const KVCache& batch4, const at::Tensor& actions,
                                    const at::Tensor& xi, double lambda_p);
// The probe of P selections in one velocity call of batch 1 + 3P (the cache of
// counterfactual_batch_many(cache, sels)); the responses share r+ and the attention.
// P = 1 is counterfactual_probe.
std::vector<ProbeResponses> counterfactual_probe_many(FlowActionHead& head, const KVCache& batch, const at::Tensor& actions,
                                                      const at::Tensor& xi, double lambda_p);

}  // namespace guard
