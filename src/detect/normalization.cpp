// Feature standardisation.
#include "guard/detect/normalization.h"

#include <cmath>
#include <stdexcept>

namespace guard {

FeatureNormalizer FeatureNormalizer::fit(const RolloutSet& set, const std::vector<std::size_t>& indices,
                                         const std::string& stream, double min_std) {
  if (indices.empty()) throw std::invalid_argument("normalizer fit: empty training split");
  const int F = guard::n_features(set.rollouts.at(indices.front()), stream);
  if (F <= 0) throw std::invalid_argument("normalizer fit: stream \"" + stream + "\" has no features");
  std::vector<double> sum(F, 0.0), sum2(F, 0.0);
  double n = 0.0;
  // two passes (mean, then centred squares) for accuracy
  for (std::size_t i : indices) {
    const RolloutFeatures& r = set.rollouts.at(i);
    const FeatureStream& x = feature_matrix(r, stream);  // (T, F)
    if (static_cast<int>(x.step_shape[0]) != F)
      throw std::invalid_argument("normalizer fit: rollout '" + r.id + "' has " + std::to_string(x.step_shape[0]) +
                                  " features, expected " + std::to_string(F));
    for (std::size_t t = 0; t < x.length(); ++t)
      for (int f = 0; f < F; ++f) {
        const float v = x.step(t)[f];
        if (!std::isfinite(v))
          throw std::invalid_argument("normalizer fit: rollout '" + r.id + "', stream \"" + stream +
                                      "\": non-finite value at t=" + std::to_string(t) + ", feature " +
                                      std::to_string(f));
        sum[f] += v;
      }
    n += static_cast<double>(x.length());
  }
  if (n == 0.0) throw std::invalid_argument("normalizer fit: training split has no steps");
  FeatureNormalizer out;
  out.mean.resize(F);
  out.scale.resize(F);
  for (int f = 0; f < F; ++f) sum[f] /= n;
  for (std::size_t i : indices) {
    const FeatureStream& x = set.rollouts[i].streams.at(stream);
    for (std::size_t t = 0; t < x.length(); ++t)
      for (int f = 0; f < F; ++f) {
        const double d = x.step(t)[f] - sum[f];
        sum2[f] += d * d;
      }
  }
  for (int f = 0; f < F; ++f) {
    const double sd = std::sqrt(sum2[f] / n);
    out.mean[f] = static_cast<float>(sum[f]);
    out.scale[f] = sd < min_std ? 1.0f : static_cast<float>(sd);
  }
  return out;
}

FeatureNormalizer FeatureNormalizer::identity(int n_features) {
  FeatureNormalizer out;
  out.mean.assign(n_features, 0.0f);
  out.scale.assign(n_features, 1.0f);
  return out;
}

int FeatureNormalizer::apply(float* x) const {
  int bad = 0;
  for (std::size_t f = 0; f < mean.size(); ++f) {
    if (!std::isfinite(x[f])) {
      x[f] = 0.0f;
      ++bad;
    } else {
      x[f] = (x[f] - mean[f]) / scale[f];
    }
  }
  return bad;
}

std::vector<std::string> FeatureNormalizer::problems() const {
  std::vector<std::string> out;
  if (mean.empty()) out.push_back("normalizer: not fitted (no features)");
  if (mean.size() != scale.size())
    out.push_back("normalizer: mean has " + std::to_string(mean.size()) + " entries, scale " +
                  std::to_string(scale.size()));
  for (std::size_t f = 0; f < scale.size(); ++f)
    if (!(scale[f] > 0.0f) || !std::isfinite(scale[f])) {
      out.push_back("normalizer: scale[" + std::to_string(f) + "] must be finite and > 0");
      break;
    }
  for (std::size_t f = 0; f < mean.size(); ++f)
    if (!std::isfinite(mean[f])) {
      out.push_back("normalizer: mean[" + std::to_string(f) + "] is not finite");
      break;
    }
  return out;
}

}  // namespace guard
