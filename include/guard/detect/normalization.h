// Per-feature standardisation, fitted on the training split only and saved with
// the detector.
#pragma once

#include <string>
#include <vector>

#include "guard/detect/feature_layout.h"

namespace guard {

// z = (x - mean) / scale per feature; scale = std, or 1 where the std is below min_std.
struct FeatureNormalizer {
  std::vector<float> mean;   // (F,)
  std::vector<float> scale;  // (F,) > 0

  // Number of features (0 = not fitted).
  int n_features() const { return static_cast<int>(mean.size()); }
  // Fits mean and population std over every step of the (T, F) stream `stream` of the given
  // rollouts (double accumulation); features with std < min_std (constant, e.g. flags never set)
  // get scale 1. Throws on an empty selection, differing F or non-finite values, naming the rollout.
  static FeatureNormalizer fit(const RolloutSet& set, const std::vector<std::size_t>& indices,
                               const std::string& stream, double min_std = 1e-6);
  // The identity normaliser for F features.
  static FeatureNormalizer identity(int n_features);
  // Normalises F values in place; non-finite inputs become 0 (the training mean).
  // Returns how many were non-finite.
  int apply(float* x) const;
  // Every problem (sizes differ, scale <= 0 or non-finite).
  std::vector<std::string> problems() const;
};

}  // namespace guard
