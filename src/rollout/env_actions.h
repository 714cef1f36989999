// The first n actions of an unnormalised chunk (1, H, A) as simulator actions: its first four
// dimensions [dx, dy, dz, grip], clipped to [-1, 1], the grip made +-1 under GripperMode::kBinary
// (loop_policy.h). Shared by the loop policies (SmolVLA, Pi0).
#pragma once

#include <torch/torch.h>

#include <algorithm>
#include <cstdint>
#include <vector>

#include "guard/rollout/loop_policy.h"
#include "guard/sim/env.h"

namespace guard::rollout::detail {

inline std::vector<sim::Action> env_actions(const at::Tensor& unnormalised_chunk, int n, GripperMode gripper) {
  torch::NoGradGuard ng;
  auto a = unnormalised_chunk[0].narrow(1, 0, 4).clamp(-1.0, 1.0).to(torch::kFloat).contiguous();
  std::vector<sim::Action> out;
  const float* p = a.data_ptr<float>();
  for (std::int64_t i = 0; i < std::min<std::int64_t>(n, a.size(0)); ++i) {
    const float grip = gripper == GripperMode::kBinary ? (p[4 * i + 3] > 0.f ? 1.f : -1.f) : p[4 * i + 3];
    out.push_back({p[4 * i], p[4 * i + 1], p[4 * i + 2], grip});
  }
  return out;
}

}  // namespace guard::rollout::detail
