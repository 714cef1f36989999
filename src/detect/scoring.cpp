// Dense causal score curves and episode scores.
#include "guard/detect/scoring.h"

#include <torch/torch.h>

#include <algorithm>
#include <stdexcept>

namespace guard {

namespace {

// Normalised copy (T, F) of a rollout's feature stream x; counts non-finite inputs.
std::vector<float> normalized_features(const FeatureNormalizer& norm, const RolloutFeatures& r,
                                       const FeatureStream& x, int* n_bad) {
  const int F = static_cast<int>(x.step_shape[0]);
  if (norm.n_features() != F)
    throw std::invalid_argument("score: rollout '" + r.id + "' has " + std::to_string(F) +
                                " features, the normaliser " + std::to_string(norm.n_features()));
  std::vector<float> z = x.data;
  int bad = 0;
  for (std::size_t t = 0; t < x.length(); ++t) bad += norm.apply(z.data() + t * static_cast<std::size_t>(F));
  if (n_bad) *n_bad = bad;
  return z;
}

// Probabilities (len,) for windows given by (start, len) over normalised z; evaluated in batches
// of right-padded windows. out[k] receives len_k values.
void batched_window_probs(const Classifier& model, const std::vector<float>& z, int F,
                          const std::vector<std::pair<std::size_t, std::size_t>>& windows, std::size_t L,
                          std::vector<std::vector<float>>& out) {
  constexpr std::size_t kBatch = 512;
  out.assign(windows.size(), {});
  for (std::size_t b0 = 0; b0 < windows.size(); b0 += kBatch) {
    const std::size_t B = std::min(kBatch, windows.size() - b0);
    auto x = torch::zeros({static_cast<int64_t>(B), static_cast<int64_t>(L), F});          // (B, L, F)
    auto valid = torch::zeros({static_cast<int64_t>(B), static_cast<int64_t>(L)}, torch::kBool);  // (B, L)
    float* xp = x.data_ptr<float>();
    bool* vp = valid.data_ptr<bool>();
    for (std::size_t k = 0; k < B; ++k) {
      const auto [s, len] = windows[b0 + k];
      std::copy(z.begin() + static_cast<std::ptrdiff_t>(s * F), z.begin() + static_cast<std::ptrdiff_t>((s + len) * F),
                xp + k * L * F);
      std::fill(vp + k * L, vp + k * L + len, true);
    }
    auto p = model.probabilities(x, valid).contiguous();  // (B, L)
    const float* pp = p.data_ptr<float>();
    for (std::size_t k = 0; k < B; ++k) {
      const std::size_t len = windows[b0 + k].second;
      out[b0 + k].assign(pp + k * L, pp + k * L + len);
    }
  }
}

}  // namespace

DenseScores dense_scores(const Classifier& model, const FeatureNormalizer& norm, int window, const RolloutFeatures& r,
                         const std::string& stream) {
  if (window < 1) throw std::invalid_argument("dense_scores: window must be >= 1, got " + std::to_string(window));
  const FeatureStream& x = feature_matrix(r, stream);  // (T, F)
  DenseScores out;
  const auto z = normalized_features(norm, r, x, &out.n_nonfinite);
  const std::size_t T = x.length(), L = static_cast<std::size_t>(window);
  std::vector<std::pair<std::size_t, std::size_t>> wins(T);
  for (std::size_t t = 0; t < T; ++t) {
    const std::size_t len = std::min(L, t + 1);
    wins[t] = {t + 1 - len, len};
  }
  std::vector<std::vector<float>> probs;
  batched_window_probs(model, z, static_cast<int>(x.step_shape[0]), wins, std::min(L, std::max<std::size_t>(T, 1)),
                       probs);
  out.q.resize(T);
  out.p_last.resize(T);
  for (std::size_t t = 0; t < T; ++t) {
    double s = 0.0;
    for (float v : probs[t]) s += v;
    out.q[t] = s / static_cast<double>(probs[t].size());
    out.p_last[t] = probs[t].back();
  }
  return out;
}

double episode_score(const Classifier& model, const FeatureNormalizer& norm, const WindowConfig& cfg,
                     const RolloutFeatures& r, const std::string& stream) {
  const FeatureStream& x = feature_matrix(r, stream);  // (T, F)
  const std::size_t T = x.length();
  if (T == 0) throw std::invalid_argument("episode_score: rollout '" + r.id + "' is empty");
  WindowConfig c = cfg;
  c.short_episodes = ShortEpisodeRule::kWholeEpisode;
  const auto refs = sample_windows({T}, c);
  const auto z = normalized_features(norm, r, x, nullptr);
  std::vector<std::pair<std::size_t, std::size_t>> wins;
  std::size_t L = 0;
  for (const auto& r : refs) {
    wins.emplace_back(r.start, r.length);
    L = std::max(L, r.length);
  }
  std::vector<std::vector<float>> probs;
  batched_window_probs(model, z, static_cast<int>(x.step_shape[0]), wins, L, probs);
  double total = 0.0;
  for (const auto& p : probs) {
    double s = 0.0;
    for (float v : p) s += v;
    total += s / static_cast<double>(p.size());
  }
  return total / static_cast<double>(probs.size());
}

}  // namespace guard
