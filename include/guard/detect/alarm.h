// The alarm rule: first dense window past calibration whose score exceeds the
// band (appendix eq. for w_i^*), and the normalised detection time d_i.
#pragma once

#include <cstddef>

#include "guard/detect/conformal.h"

namespace guard {

// Outcome of the alarm rule on one rollout.
struct AlarmResult {
  bool alarm = false;          // some window t >= t0 had q(t) > tau(t)
  std::size_t t_alarm = 0;     // its step t_{i,w*} (valid when alarm)
  std::size_t w_star = 0;      // its 1-based dense-window index w* = t_alarm + 1 (0 when no alarm)
  std::size_t n_windows = 0;   // W_i = T: dense windows over the full rollout, calibration included
  double detection_time = 1.0; // d_i = w*/W_i, 1 when no alarm
};

// Applies the rule with tau(t) = B_alpha(u(t)), u(t) = (t - t0)/(T-1 - t0); no alarm
// before t0 (calibration) or on an empty curve.
AlarmResult first_alarm(const ScoreCurve& curve, const FunctionalConformalBand& band, double alpha);

}  // namespace guard
