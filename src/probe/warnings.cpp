#include "guard/probe/warnings.h"

#include <sstream>

namespace guard {

std::int64_t ProbeWarnings::total() const {
  return zero_response_norm + zero_language_diff + zero_action_norm + nonfinite_saliency +
         nonfinite_response + nonfinite_cache + calibration_skipped;
}

std::string ProbeWarnings::summary() const {
  std::ostringstream os;
  const char* sep = "";
  auto add = [&](const char* name, std::int64_t n) {
    if (n == 0) return;
    os << sep << name << "=" << n;
    sep = " ";
  };
  add("zero_response_norm", zero_response_norm);
  add("zero_language_diff", zero_language_diff);
  add("zero_action_norm", zero_action_norm);
  add("nonfinite_saliency", nonfinite_saliency);
  add("nonfinite_response", nonfinite_response);
  add("nonfinite_cache", nonfinite_cache);
  add("calibration_skipped", calibration_skipped);
  const auto s = os.str();
  return s.empty() ? "none" : s;
}

}  // namespace guard
