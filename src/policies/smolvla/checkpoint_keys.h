// Internal: the LeRobot key prefixes and small helpers shared by the torch-free
// checkpoint-folder parser (checkpoint_config.cpp) and the weights loader and
// writer (checkpoint.cpp). Torch-free and header-only.
#pragma once

#include <cstdint>
#include <sstream>
#include <string>
#include <vector>

namespace guard {
namespace smolvla {
namespace checkpoint_keys {

inline const std::string kVlm = "model.vlm_with_expert.vlm.model.";
inline const std::string kExpert = "model.vlm_with_expert.lm_expert.";

// "[a, b, c]".
inline std::string shape_str(const std::vector<std::int64_t>& s) {
  std::ostringstream os;
  os << "[";
  for (std::size_t i = 0; i < s.size(); ++i) os << (i ? ", " : "") << s[i];
  os << "]";
  return os.str();
}

// Keys as LeRobot writes them: always with the leading "model.".
inline std::string canonical(const std::string& key) { return key.rfind("model.", 0) == 0 ? key : "model." + key; }

}  // namespace checkpoint_keys
}  // namespace smolvla
}  // namespace guard
