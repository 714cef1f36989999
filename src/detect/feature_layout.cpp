// The detector's view of a rollout: the layout, the (T, F) feature matrix, its
// problems and the calibration flags.
#include "guard/detect/feature_layout.h"

#include <cmath>
#include <sstream>
#include <stdexcept>

namespace guard {

std::vector<std::string> FeatureLayout::problems(int n_features) const {
  std::vector<std::string> out;
  if (calibration_index < -1 || calibration_index >= n_features)
    out.push_back("feature layout: calibration_index " + std::to_string(calibration_index) +
                  " outside [-1, " + std::to_string(n_features - 1) + "]");
  if (lse_index < -1 || lse_index >= n_features)
    out.push_back("feature layout: lse_index " + std::to_string(lse_index) + " outside [-1, " +
                  std::to_string(n_features - 1) + "]");
  return out;
}

const FeatureStream& feature_matrix(const RolloutFeatures& r, const std::string& stream) {
  const FeatureStream& s = r.stream(stream);
  if (s.step_shape.size() != 1)
    throw std::invalid_argument("rollout " + r.id + ": stream \"" + stream + "\" must be (T, F), got " +
                                std::to_string(s.step_shape.size() + 1) + " dimensions");
  return s;
}

int n_features(const RolloutFeatures& r, const std::string& stream) {
  return static_cast<int>(feature_matrix(r, stream).step_shape[0]);
}

std::vector<std::string> feature_problems(const RolloutFeatures& r, const std::string& stream) {
  std::vector<std::string> out;
  const std::string where = "rollout '" + r.id + "'";
  const std::string field = where + ", stream \"" + stream + "\"";
  if (!r.has(stream)) {
    out.push_back(field + ": missing");
    return out;
  }
  const FeatureStream& s = r.streams.at(stream);
  if (s.step_shape.size() != 1) {
    out.push_back(field + ": expected (T, F), got " + std::to_string(s.step_shape.size() + 1) + " dimensions");
    return out;
  }
  const std::size_t F = s.step_size();
  if (F == 0) {
    out.push_back(field + ": expected F > 0, got " + std::to_string(s.step_shape[0]));
    return out;
  }
  if (s.data.size() % F != 0)
    out.push_back(field + ": size " + std::to_string(s.data.size()) + " is not a multiple of F=" + std::to_string(F));
  const std::size_t T = s.length();
  if (T == 0) out.push_back(field + ": expected at least one step, got 0");
  if (!r.calib.empty() && r.calib.size() != T)
    out.push_back(where + ", field calib: expected " + std::to_string(T) + " flags, got " +
                  std::to_string(r.calib.size()));
  for (std::size_t t = 0; t < r.calib.size(); ++t)
    if (r.calib[t] > 1) {
      out.push_back(where + ", field calib: expected 0/1, got " + std::to_string(r.calib[t]) + " at t=" +
                    std::to_string(t));
      break;
    }
  for (std::size_t i = 0; i < s.data.size(); ++i)
    if (!std::isfinite(s.data[i])) {
      std::ostringstream m;
      m << field << ": non-finite value " << s.data[i] << " at t=" << i / F << ", feature " << i % F;
      out.push_back(m.str());
      break;
    }
  return out;
}

std::vector<std::uint8_t> calibration_flags(const RolloutFeatures& r, const std::string& stream,
                                            const FeatureLayout& layout) {
  if (!r.calib.empty()) return r.calib;
  const FeatureStream& s = feature_matrix(r, stream);
  const int F = static_cast<int>(s.step_shape[0]);
  const std::size_t T = s.length();
  std::vector<std::uint8_t> c(T, 0);
  if (layout.calibration_index >= 0 && layout.calibration_index < F)
    for (std::size_t t = 0; t < T; ++t) c[t] = s.step(t)[layout.calibration_index] > 0.5f ? 1 : 0;
  return c;
}

std::size_t post_calibration_start(const std::vector<std::uint8_t>& calib) {
  for (std::size_t t = calib.size(); t-- > 0;)
    if (calib[t]) return t + 1;
  return 0;
}

std::size_t post_calibration_start(const RolloutFeatures& r, const std::string& stream, const FeatureLayout& layout) {
  if (!r.calib.empty()) return post_calibration_start(r.calib);
  return post_calibration_start(calibration_flags(r, stream, layout));
}

void calibration_from_feature(RolloutFeatures& r, const std::string& stream, int index) {
  const FeatureStream& s = feature_matrix(r, stream);
  const int F = static_cast<int>(s.step_shape[0]);
  if (index < 0 || index >= F)
    throw std::invalid_argument("rollout " + r.id + ": calibration feature index " + std::to_string(index) +
                                " outside [0, " + std::to_string(F - 1) + "]");
  const std::size_t T = s.length();
  r.calib.assign(T, 0);
  for (std::size_t t = 0; t < T; ++t) r.calib[t] = s.step(t)[index] > 0.5f ? 1 : 0;
}

}  // namespace guard
