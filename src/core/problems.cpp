#include "guard/core/problems.h"

#include <stdexcept>

namespace guard {

void throw_if_problems(const std::vector<std::string>& problems) {
  if (problems.empty()) return;
  std::string msg = problems.front();
  for (std::size_t i = 1; i < problems.size(); ++i) msg += "; " + problems[i];
  throw std::invalid_argument(msg);
}

}  // namespace guard
