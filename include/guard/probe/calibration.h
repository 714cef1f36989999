// Per-episode online calibration (paper eqs. 10-11): over the calibration
// window C = [calib_start, calib_end] of chunk-generation steps,
//   C = mean_{u in C} S_u (E_u + eps)^gamma,
// after it theta_t = mu C / (E_t + eps)^gamma and b_t = 1[S_t < theta_t].
//
// Conventions during calibration (documented choice, the paper leaves them
// open): c_t = 1 for every step t <= calib_end (warm-up steps before the
// window included: the calibration is ongoing until C is final), so the
// first post-calibration step is t0 = calib_end + 1 as in the conformal
// appendix; b_t = 0 while c_t = 1; theta_t = 0 before the window, and inside
// the window theta_t uses the running constant over [calib_start, t], so the
// feature is causal and equals the final theta formula at t = calib_end.
#pragma once

#include <cstdint>

#include "guard/probe/config.h"
#include "guard/probe/warnings.h"

namespace guard {

class OnlineCalibration {
 public:
  struct Output {
    double theta = 0;  // adaptive threshold theta_t
    int c = 1;         // 1 while calibrating
    int b = 0;         // low-sensitivity event
  };

  explicit OnlineCalibration(const ProbeConfig& config);

  // Starts a new episode at step 0.
  void reset();
  // Consumes the diagnostics of the next chunk step; returns theta, c, b.
  // Non-finite S or E inside the window is skipped and counted.
  Output update(double S, double E, ProbeWarnings* warnings);

  // Step index the next update will get.
  std::int64_t step() const { return t_; }
  // True once the window is over and C is final.
  bool calibrated() const { return t_ > config_.calib_end; }
  // Running (or final) calibration constant; NaN before any window step.
  double constant() const;
  // Window steps that entered C.
  std::int64_t n_window_steps() const { return n_; }

 private:
  ProbeConfig config_;
  std::int64_t t_ = 0;
  std::int64_t n_ = 0;
  double sum_ = 0;
};

}  // namespace guard
