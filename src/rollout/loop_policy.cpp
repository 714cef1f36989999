// GripperMode's names (loop_policy.h).
#include "guard/rollout/loop_policy.h"

#include <stdexcept>
#include <string>

namespace guard::rollout {

GripperMode parse_gripper_mode(const std::string& s) {
  if (s == "continuous") return GripperMode::kContinuous;
  if (s == "binary") return GripperMode::kBinary;
  throw std::invalid_argument("gripper mode: expected 'continuous' or 'binary', got '" + s + "'");
}

const char* gripper_mode_name(GripperMode m) { return m == GripperMode::kBinary ? "binary" : "continuous"; }

}  // namespace guard::rollout
