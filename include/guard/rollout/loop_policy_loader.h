// One loader for the closed loop's policy: a LeRobot checkpoint folder is
// SmolVLA or Pi0 by its config.json's "type", and every command that takes
// `--policy DIR` (guard rollout, eval-policy, demo, bench) loads it here.
#pragma once

#include <memory>
#include <string>

#include "guard/rollout/loop_policy.h"

namespace guard::rollout {

// The policy types a folder may name.
inline constexpr const char* kPolicyTypeSmolVla = "smolvla";
inline constexpr const char* kPolicyTypePi0 = "pi0";

// config.json's "type" of a folder, "smolvla" or "pi0"; anything else throws
// std::runtime_error in one line naming the file, the field and what was expected
// (a missing or unreadable config.json, JSON that is not an object, no "type").
std::string policy_folder_type(const std::string& dir);

// SmolVlaLoopPolicy::load or Pi0LoopPolicy::load by policy_folder_type(dir);
// n_action_steps <= 0 uses the folder's config; `gripper` as in loop_policy.h.
std::unique_ptr<LoopPolicy> load_loop_policy(const std::string& dir, int n_action_steps = 0,
                                             GripperMode gripper = GripperMode::kContinuous);

}  // namespace guard::rollout
