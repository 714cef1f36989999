// The online monitor a robot loop calls: per-episode state over a shared const
// Detector; step(x_t) costs one classifier pass over the last L steps (O(L)),
// independent of the episode's history.
//
//   guard::Detector det = guard::Detector::load("model/guard_detector");
//   guard::MonitorState mon(det);            // one per episode (or reset() between them)
//   for (each control step) {
//     guard::MonitorOutput o = mon.step(x.data());   // x: F features [S,B,E,G,theta,c,b]
//     if (o.alarm) stop_robot();
//   }
#pragma once

#include <cstddef>
#include <string>
#include <vector>

#include "guard/detect/detector.h"

namespace guard {

// Per-episode options.
struct MonitorOptions {
  std::size_t horizon = 0;  // expected rollout length T (normalised time u = (t-t0)/(T-1-t0), clamped to [0,1]); 0 = detector's
  double alpha = -1.0;      // miscoverage level; <= 0 = detector's
  bool wait_for_calibration = true;  // with a calibration feature: no alarm before a c_t = 1 phase has ended
                                     // (matches the offline t^0 = 1 + max{t: c_t = 1}); false: t^0 = 0 until c_t = 1

  // Every problem (alpha must be < 1).
  std::vector<std::string> problems() const;
};

// What one step returns.
struct MonitorOutput {
  std::size_t t = 0;        // step index (0-based since reset)
  double p = 0.0;           // p_t^{(t)}: classifier probability at the newest step
  double q = 0.0;           // q(t): mean probability over the causal window
  double threshold = 0.0;   // tau(t) = B_alpha(u(t)); NaN while calibrating
  bool calibrating = false; // c_t = 1: alarms suppressed
  bool alarm = false;       // q(t) > tau(t) at this step (after calibration)
  bool alarmed = false;     // some step since reset() raised an alarm
  int n_nonfinite = 0;      // non-finite features in x_t (replaced by the training mean)
};

// Mutable per-episode state: the last L normalised steps, t, t^0 and the latched alarm.
// The Detector must outlive it. Not shared between threads (one per episode/robot).
class MonitorState {
 public:
  // State for one episode over det (throws on invalid options).
  explicit MonitorState(const Detector& det, const MonitorOptions& options = {});
  // Starts a new episode (keeps the options).
  void reset();
  // Consumes x_t (F floats); c_t is read from x_t[layout.calibration_index] (none when -1).
  MonitorOutput step(const float* x);
  // Same with F floats in a vector (throws when the size is not F).
  MonitorOutput step(const std::vector<float>& x);
  // Consumes x_t with an explicit calibration flag.
  MonitorOutput step(const float* x, bool calibrating);

  // Steps since reset().
  std::size_t steps() const { return t_; }
  // Non-finite feature values seen since reset().
  std::size_t n_nonfinite() const { return nonfinite_; }
  // First alarm step since reset(), or -1.
  long first_alarm_step() const { return first_alarm_; }

 private:
  const Detector* det_;
  MonitorOptions opt_;
  std::size_t horizon_ = 0;
  double lambda_ = 0.0;
  std::vector<float> window_;  // (L, F) normalised, oldest first; `filled_` rows valid
  std::vector<float> probs_;   // (L,) scratch
  std::size_t filled_ = 0;
  std::size_t t_ = 0;
  std::size_t t0_ = 0;
  bool calibrated_once_ = false;
  long first_alarm_ = -1;
  std::size_t nonfinite_ = 0;
};

}  // namespace guard
