#include "guard/probe/ablation.h"

#include <torch/torch.h>

#include <stdexcept>

namespace guard {

namespace {

at::Tensor index_tensor(const std::vector<std::int64_t>& idx) {
  return torch::tensor(idx, torch::kLong);
}

void check_targets(const KVCache& cache, const std::vector<std::int64_t>& targets) {
  for (auto i : targets) {
    if (i < 0 || i >= cache.n_positions())
      throw std::invalid_argument("mean ablation: position " + std::to_string(i) + " outside the cache");
    const auto kind = cache.kinds[static_cast<std::size_t>(i)];
    if (kind != TokenKind::kVisual && kind != TokenKind::kLanguage)
      throw std::invalid_argument("mean ablation: position " + std::to_string(i) + " is " +
                                  token_kind_name(kind) + "; only visual and language positions are ablated");
  }
}

}  // namespace

ModalityMean modality_mean(const KVCache& cache, const std::vector<std::int64_t>& positions) {
  if (positions.empty()) throw std::invalid_argument("modality_mean: empty modality set");
  torch::NoGradGuard no_grad;
  auto idx = index_tensor(positions);
  ModalityMean m;
  for (std::size_t l = 0; l < cache.keys.size(); ++l) {
    m.keys.push_back(cache.keys[l].index_select(2, idx).mean(2, /*keepdim=*/true));
    m.values.push_back(cache.values[l].index_select(2, idx).mean(2, /*keepdim=*/true));
  }
  return m;
}

KVCache mean_ablate(const KVCache& cache, const std::vector<std::int64_t>& targets, const ModalityMean& mean) {
  check_targets(cache, targets);
  torch::NoGradGuard no_grad;
  KVCache out = cache.clone();
  if (targets.empty()) return out;
  auto idx = index_tensor(targets);
  const auto k = static_cast<std::int64_t>(targets.size());
  for (std::size_t l = 0; l < out.keys.size(); ++l) {
    out.keys[l].index_copy_(2, idx, mean.keys[l].expand({-1, -1, k, -1}));
    out.values[l].index_copy_(2, idx, mean.values[l].expand({-1, -1, k, -1}));
  }
  return out;
}

KVCache counterfactual_batch(const KVCache& cache, const Selection& sel) {
  check_targets(cache, sel.visual);
  check_targets(cache, sel.language);
  torch::NoGradGuard no_grad;
  const auto mean_vis = modality_mean(cache, cache.positions(TokenKind::kVisual));
  const auto mean_lang = modality_mean(cache, cache.positions(TokenKind::kLanguage));
  KVCache out = cache.repeat_batch(4);
  auto iv = index_tensor(sel.visual);
  auto il = index_tensor(sel.language);
  const auto kv = static_cast<std::int64_t>(sel.visual.size());
  const auto kl = static_cast<std::int64_t>(sel.language.size());
  for (std::size_t l = 0; l < out.keys.size(); ++l) {
    for (int which = 0; which < 2; ++which) {
      at::Tensor& t = which == 0 ? out.keys[l] : out.values[l];                 // (4, H, N, D)
      const at::Tensor& mv = which == 0 ? mean_vis.keys[l] : mean_vis.values[l];   // (1, H, 1, D)
      const at::Tensor& ml = which == 0 ? mean_lang.keys[l] : mean_lang.values[l];
      for (int b : {kMinusVisual, kMinusBoth})
        if (kv > 0) t[b].index_copy_(1, iv, mv[0].expand({-1, kv, -1}));
      for (int b : {kMinusLanguage, kMinusBoth})
        if (kl > 0) t[b].index_copy_(1, il, ml[0].expand({-1, kl, -1}));
    }
  }
  return out;
}

}  // namespace guard
