// How GUARD's detector reads a rollout (paper section 3.6, appendix "Functional
// Conformal Prediction"): its input is the (T, F) feature matrix of one named stream
// of a guard::RolloutFeatures (guard/core/rollout_features.h), by default "guard"
// with x_t = [S, B, E, G, theta, c, b]; the layout says where the calibration flag
// c_t and the low-sensitivity event b_t sit in x_t. Every detect function takes
// the rollout (or set) and the stream name; nothing is copied into another type.
#pragma once

#include <cstddef>
#include <cstdint>
#include <string>
#include <vector>

#include "guard/core/rollout_features.h"

namespace guard {

// Where the GUARD-specific flags live inside a feature vector. GUARD's stream is
// x_t = [S, B, E, G, theta, c, b]; other streams (ablations, baselines) may have neither.
struct FeatureLayout {
  int calibration_index = 5;  // index of c_t (calibration active), -1 = none
  int lse_index = 6;          // index of b_t (low-sensitivity event), -1 = none

  // Every problem with this layout for streams of n_features features (empty = valid).
  std::vector<std::string> problems(int n_features) const;
};

// The stream `stream` of r as a (T, F) matrix (step_shape {F}); throws std::invalid_argument
// naming the rollout and the stream when it is absent or has another step shape.
const FeatureStream& feature_matrix(const RolloutFeatures& r, const std::string& stream);
// F of that matrix (throws like feature_matrix).
int n_features(const RolloutFeatures& r, const std::string& stream);

// Every problem of r as detector input (the stream absent or not (T, F), no steps, non-finite
// values, calib flags of the wrong length or not 0/1), each naming the rollout and the field.
std::vector<std::string> feature_problems(const RolloutFeatures& r, const std::string& stream);

// The calibration flags c_t of r: its calib when recorded, else c_t = x_t[layout.calibration_index] > 0.5
// of the stream when that column exists, else all 0. (T,)
std::vector<std::uint8_t> calibration_flags(const RolloutFeatures& r, const std::string& stream,
                                            const FeatureLayout& layout);

// First post-calibration step t^0 = 1 + max{t : c_t = 1}, 0 when no step is flagged
// (appendix eq. for t_i^0). May equal T when calibration lasts to the end.
std::size_t post_calibration_start(const std::vector<std::uint8_t>& calib);
// The same for r's calibration_flags.
std::size_t post_calibration_start(const RolloutFeatures& r, const std::string& stream, const FeatureLayout& layout);

// Sets r.calib from feature column `index` of the stream (c_t = 1 where the value > 0.5).
void calibration_from_feature(RolloutFeatures& r, const std::string& stream, int index);

}  // namespace guard
