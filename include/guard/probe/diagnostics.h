// GUARD's instantaneous diagnostics (paper eqs. 6-9): sensitivity S, modality
// bias B, attention entropy E and grounding efficiency G.
#pragma once

#include <ATen/core/Tensor.h>

#include "guard/probe/counterfactual_probe.h"
#include "guard/probe/warnings.h"

namespace guard {

struct Diagnostics {
  double S = 0;  // ||r+ - r^-both|| / (||r+|| + eps)
  double B = 0;  // ||r+ - r^-vis|| / (||r+ - r^-lang|| + eps)
  double E = 0;  // head-averaged final-layer attention entropy, in [0, log N]
  double G = 0;  // S / (E + eps)
};

// E from attention probabilities (heads, Q, N): P_bar = mean over heads, then
// -1/|Q| sum_q sum_i P_bar log(P_bar + eps).
double attention_entropy(const at::Tensor& probs, double eps);

// S, B, E, G of one probe. Zero norms are counted in warnings (may be null);
// every value stays finite for finite responses.
Diagnostics compute_diagnostics(const ProbeResponses& r, double eps, ProbeWarnings* warnings);

}  // namespace guard
