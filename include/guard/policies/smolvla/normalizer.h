// LeRobot's feature normalisation (the normalizer/unnormalizer processor
// steps): per feature a mode and its statistics, stored in a safetensors state
// file with flat keys "<feature>.<stat>" (observation.state.mean, action.std, ...).
#pragma once

#include <ATen/core/Tensor.h>

#include <map>
#include <string>
#include <vector>

namespace guard {
namespace smolvla {

// How a feature is normalised.
enum class NormMode { kIdentity, kMeanStd, kMinMax, kQuantiles };

// Parses "IDENTITY", "MEAN_STD", "MIN_MAX", "QUANTILES"; throws naming `where` otherwise.
NormMode parse_norm_mode(const std::string& s, const std::string& where);
// The LeRobot spelling of a mode.
const char* norm_mode_name(NormMode mode);

// Statistics and mode of one feature.
struct FeatureStats {
  NormMode mode = NormMode::kIdentity;
  std::map<std::string, std::vector<float>> stats;  // "mean", "std", "min", "max", "q01", "q99" -> (dim)
};

// Normalisation of named features.
struct Normalizer {
  std::map<std::string, FeatureStats> features;
  double eps = 1e-8;  // added to std / range

  // MEAN_STD: (x - mean) / (std + eps); MIN_MAX: 2 (x - min) / (max - min + eps) - 1;
  // QUANTILES: 2 (x - q01) / (q99 - q01 + eps) - 1 over the last dim of x (..., dim).
  // Features without an entry, or IDENTITY, pass through.
  at::Tensor normalize(const std::string& feature, const at::Tensor& x) const;
  // The inverse as LeRobot computes it (eps left out: x * std + mean, ...).
  at::Tensor unnormalize(const std::string& feature, const at::Tensor& x) const;
  // Every problem (missing statistics for a mode, size mismatches, non-finite values).
  std::vector<std::string> problems() const;
  // Flat "<feature>.<stat>" map as stored in LeRobot's state files.
  std::map<std::string, std::vector<float>> flat() const;
};

}  // namespace smolvla
}  // namespace guard
