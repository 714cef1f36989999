// The exception type of the simulator area.
#pragma once

#include <stdexcept>

namespace guard::sim {

// Thrown for a bad scene file, an unknown task id, an invalid configuration,
// an offscreen-rendering failure or a fatal MuJoCo error; what() is one line
// naming the file or field and what was expected.
class SimError : public std::runtime_error {
 public:
  using std::runtime_error::runtime_error;
};

}  // namespace guard::sim
