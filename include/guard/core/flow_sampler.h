// Euler sampling of a flow-matching action chunk in the LeRobot/openpi
// convention: x_t = t * noise + (1 - t) * action, integrated from t = 1
// (noise) to t = 0 (action) in K equal steps, x <- x + dt * v(x, t), dt = -1/K.
#pragma once

#include <ATen/core/Tensor.h>

#include <cstdint>
#include <vector>

#include "guard/core/action_head.h"

namespace guard {

// Returns the sampled chunk (B, H, A) from noise (B, H, A) after n_steps
// Euler steps. Only the last n_grad_steps steps record autograd history (0:
// none, plain inference; n_steps: the whole chain); earlier steps run under
// no-grad, so the result is numerically the same for every n_grad_steps.
at::Tensor sample_flow(FlowActionHead& head, const KVCache& cache, const at::Tensor& noise,
                       int n_steps, int n_grad_steps = 0);

// The time of Euler step k of n (1.0, 1 - 1/n, ..., 1/n).
double flow_step_time(int k, int n_steps);

// Standard-normal noise of `shape` from an explicit seed (CPU generator):
// the same seed gives the same tensor.
at::Tensor gaussian_noise(const std::vector<std::int64_t>& shape, std::uint64_t seed);

}  // namespace guard
