// Reading the "threshold" entry of a method's JSON config (private).
#pragma once

#include <exception>
#include <string>
#include <vector>

#include "guard/baselines/failure_scorer.h"
#include "json_util.h"

namespace guard::baselines::detail {

// Parses rd's "threshold" object over t when present; a bad entry becomes one line of extra.
inline void read_threshold(JsonReader& rd, ThresholdConfig& t, std::vector<std::string>& extra) {
  if (const auto* j = rd.raw("threshold")) {
    try {
      t = threshold_from_json(*j, t);
    } catch (const std::exception& e) {
      extra.push_back(e.what());
    }
  }
}

}  // namespace guard::baselines::detail
