// The one way a config's validate() reports what problems() found.
#pragma once

#include <string>
#include <vector>

namespace guard {

// Throws std::invalid_argument whose message is every problem joined by "; "
// (nothing happens when problems is empty).
void throw_if_problems(const std::vector<std::string>& problems);

}  // namespace guard
