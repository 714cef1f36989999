// Scores of a classifier on a rollout's (T, F) feature stream: the dense causal curve q(t) with
// L_t = min(L, t+1) (appendix eq. for q_i(t)) and the threshold-free episode score
// Q = mean of q_mean over the sampled (w, n) windows (paper section 4.3).
#pragma once

#include <string>
#include <vector>

#include "guard/detect/classifier.h"
#include "guard/detect/feature_layout.h"
#include "guard/detect/normalization.h"
#include "guard/detect/windows.h"

namespace guard {

// The dense causal evaluation of one episode.
struct DenseScores {
  std::vector<double> q;       // (T,) q(t) = mean of p^{(t)} over the window ending at t
  std::vector<double> p_last;  // (T,) p^{(t)}_t, the probability at the window's last step
  int n_nonfinite = 0;         // non-finite features replaced by the training mean
};

// Evaluates every causal window [t - L_t + 1, t], t = 0..T-1, of r's stream `stream` in batches
// (no history beyond L).
DenseScores dense_scores(const Classifier& model, const FeatureNormalizer& norm, int window, const RolloutFeatures& r,
                         const std::string& stream);

// Q = (1/W) sum_w q_mean^{(w)} over the windows sample_windows() draws for this rollout with
// cfg (a rollout shorter than w is scored on its whole length, whatever the short rule).
double episode_score(const Classifier& model, const FeatureNormalizer& norm, const WindowConfig& cfg,
                     const RolloutFeatures& r, const std::string& stream);

}  // namespace guard
