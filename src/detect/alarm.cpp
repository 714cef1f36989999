// Alarm rule.
#include "guard/detect/alarm.h"

namespace guard {

AlarmResult first_alarm(const ScoreCurve& curve, const FunctionalConformalBand& band, double alpha) {
  AlarmResult r;
  const std::size_t T = curve.q.size();
  r.n_windows = T;
  if (T == 0 || curve.t0 >= T) return r;
  const double lam = band.lambda(alpha);
  const std::size_t last = T - 1;
  for (std::size_t t = curve.t0; t < T; ++t) {
    const double tau = band.threshold_with_lambda(normalized_time(t, curve.t0, last), lam);
    if (curve.q[t] > tau) {
      r.alarm = true;
      r.t_alarm = t;
      r.w_star = t + 1;
      r.detection_time = static_cast<double>(r.w_star) / static_cast<double>(T);
      return r;
    }
  }
  return r;
}

}  // namespace guard
