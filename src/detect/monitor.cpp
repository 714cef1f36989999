// Online monitor: a sliding window of the last L normalised steps.
#include "guard/detect/monitor.h"

#include <cmath>
#include <cstring>
#include <stdexcept>

namespace guard {

std::vector<std::string> MonitorOptions::problems() const {
  std::vector<std::string> out;
  if (!(alpha < 1.0) || std::isnan(alpha)) out.push_back("monitor: alpha must be < 1 (<= 0 = detector's), got " + std::to_string(alpha));
  return out;
}

MonitorState::MonitorState(const Detector& det, const MonitorOptions& options) : det_(&det), opt_(options) {
  const auto p = opt_.problems();
  if (!p.empty()) throw std::invalid_argument(p.front());
  horizon_ = opt_.horizon > 0 ? opt_.horizon : det.horizon();
  lambda_ = det.band().lambda(opt_.alpha > 0.0 ? opt_.alpha : det.alpha());
  const std::size_t L = static_cast<std::size_t>(det.window().length), F = static_cast<std::size_t>(det.n_features());
  window_.assign(L * F, 0.0f);
  probs_.assign(L, 0.0f);
  reset();
}

void MonitorState::reset() {
  filled_ = 0;
  t_ = 0;
  t0_ = 0;
  calibrated_once_ = false;
  first_alarm_ = -1;
  nonfinite_ = 0;
}

MonitorOutput MonitorState::step(const float* x) {
  const int ci = det_->layout().calibration_index;
  const bool calibrating = ci >= 0 && x[ci] > 0.5f;
  return step(x, calibrating);
}

MonitorOutput MonitorState::step(const std::vector<float>& x) {
  if (static_cast<int>(x.size()) != det_->n_features())
    throw std::invalid_argument("monitor step: expected " + std::to_string(det_->n_features()) + " features, got " +
                                std::to_string(x.size()));
  return step(x.data());
}

MonitorOutput MonitorState::step(const float* x, bool calibrating) {
  const std::size_t L = static_cast<std::size_t>(det_->window().length), F = static_cast<std::size_t>(det_->n_features());
  // slide the window (O(L F) copy) and append the normalised step
  if (filled_ == L) {
    std::memmove(window_.data(), window_.data() + F, (L - 1) * F * sizeof(float));
    --filled_;
  }
  float* row = window_.data() + filled_ * F;
  std::memcpy(row, x, F * sizeof(float));
  MonitorOutput out;
  out.t = t_;
  out.n_nonfinite = det_->normalizer().apply(row);
  nonfinite_ += static_cast<std::size_t>(out.n_nonfinite);
  ++filled_;

  // one classifier pass over the causal window [t - L_t + 1, t]
  det_->classifier().window_probabilities(window_.data(), filled_, probs_.data());
  double s = 0.0;
  for (std::size_t k = 0; k < filled_; ++k) s += probs_[k];
  out.q = s / static_cast<double>(filled_);
  out.p = probs_[filled_ - 1];

  // calibration masking: t^0 = 1 + last calibrating step
  out.calibrating = calibrating;
  if (calibrating) {
    t0_ = t_ + 1;
    calibrated_once_ = true;
  }
  const bool masked = calibrating || (opt_.wait_for_calibration && det_->layout().calibration_index >= 0 && !calibrated_once_);
  if (masked) {
    out.threshold = std::nan("");
  } else {
    const std::size_t last = horizon_ > 0 ? horizon_ - 1 : 0;
    out.threshold = det_->band().threshold_with_lambda(normalized_time(t_, t0_, last), lambda_);
    out.alarm = std::isfinite(out.q) && out.q > out.threshold;
    if (out.alarm && first_alarm_ < 0) first_alarm_ = static_cast<long>(t_);
  }
  out.alarmed = first_alarm_ >= 0;
  ++t_;
  return out;
}

}  // namespace guard
