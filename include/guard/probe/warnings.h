// Counters of numerical trouble met by the probe inside the control loop.
// Nothing here ever stops the loop: the step goes on and the count is kept.
#pragma once

#include <cstdint>
#include <string>

namespace guard {

struct ProbeWarnings {
  std::int64_t zero_response_norm = 0;   // ||r+|| ~ 0: S is finite only through eps
  std::int64_t zero_language_diff = 0;   // ||r+ - r^-lang|| ~ 0: B is finite only through eps
  std::int64_t zero_action_norm = 0;     // ||A|| = 0: Phi has no gradient, saliency is 0
  std::int64_t nonfinite_saliency = 0;   // NaN/Inf gradient entries (set to 0)
  std::int64_t nonfinite_response = 0;   // NaN/Inf in a probe response (step flagged not ok)
  std::int64_t nonfinite_cache = 0;      // NaN/Inf in the input cache (step flagged not ok)
  std::int64_t calibration_skipped = 0;  // non-finite S or E inside the calibration window

  // Sum of all counters.
  std::int64_t total() const;
  // "name=count" for every non-zero counter, or "none".
  std::string summary() const;
};

}  // namespace guard
