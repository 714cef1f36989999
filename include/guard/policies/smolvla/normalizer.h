// LeRobot's feature normalisation (the normalizer/unnormalizer processor
// steps): per feature a mode and its statistics, stored in a safetensors state
// file with flat keys "<feature>.<stat>" (observation.state.mean, action.std, ...).
// NormMode, FeatureStats and the statistics with their checks (NormalizerStats:
// features, eps, problems(), flat()) are torch-free, in config.h; Normalizer
// adds the tensor operations.
#pragma once

#include <ATen/core/Tensor.h>

#include <map>
#include <string>
#include <vector>

#include "guard/policies/smolvla/config.h"

namespace guard {
namespace smolvla {

// Normalisation of named features (features, eps, problems() and flat() from NormalizerStats).
struct Normalizer : NormalizerStats {
  // MEAN_STD: (x - mean) / (std + eps); MIN_MAX: 2 (x - min) / (max - min + eps) - 1;
  // QUANTILES: 2 (x - q01) / (q99 - q01 + eps) - 1 over the last dim of x (..., dim).
  // Features without an entry, or IDENTITY, pass through.
  at::Tensor normalize(const std::string& feature, const at::Tensor& x) const;
  // The inverse as LeRobot computes it (eps left out: x * std + mean, ...).
  at::Tensor unnormalize(const std::string& feature, const at::Tensor& x) const;
};

}  // namespace smolvla
}  // namespace guard
