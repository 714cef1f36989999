#include "guard/probe/calibration.h"

#include <cmath>
#include <limits>

namespace guard {

OnlineCalibration::OnlineCalibration(const ProbeConfig& config) : config_(config) { config_.validate(); }

void OnlineCalibration::reset() {
  t_ = 0;
  n_ = 0;
  sum_ = 0;
}

double OnlineCalibration::constant() const {
  return n_ > 0 ? sum_ / static_cast<double>(n_) : std::numeric_limits<double>::quiet_NaN();
}

OnlineCalibration::Output OnlineCalibration::update(double S, double E, ProbeWarnings* warnings) {
  const std::int64_t t = t_++;
  const double denom = std::pow(E + config_.eps, config_.gamma);
  Output out;
  if (t < config_.calib_start) {
    out.c = 1;
    out.theta = 0.0;
    return out;
  }
  if (t <= config_.calib_end) {
    if (std::isfinite(S) && std::isfinite(E)) {
      sum_ += S * denom;
      ++n_;
    } else if (warnings) {
      ++warnings->calibration_skipped;
    }
    out.c = 1;
    out.theta = n_ > 0 ? config_.mu * constant() / denom : 0.0;
    return out;
  }
  out.c = 0;
  out.theta = config_.mu * constant() / denom;  // NaN when the window had no finite step
  out.b = S < out.theta ? 1 : 0;                // false for NaN
  return out;
}

}  // namespace guard
