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
  return counterfactual_batch_many(cache, {sel});
}

KVCache counterfactual_batch_many(const KVCache& cache, const std::vector<Selection>& sels) {
  for (const auto& sel : sels) {
    check_targets(cache, sel.visual);
    check_targets(cache, sel.language);
  }
  torch::NoGradGuard no_grad;
  const auto mean_vis = modality_mean(cache, cache.positions(TokenKind::kVisual));
  const auto mean_lang = modality_mean(cache, cache.positions(TokenKind::kLanguage));
  KVCache out = cache.repeat_batch(1 + 3 * static_cast<std::int64_t>(sels.size()));
  for (std::size_t p = 0; p < sels.size(); ++p) {
    const int row = 3 * static_cast<int>(p);  // rows row+1..row+3 hold this selection's ablations
    auto iv = index_tensor(sels[p].visual);
    auto il = index_tensor(sels[p].language);
    const auto kv = static_cast<std::int64_t>(sels[p].visual.size());
    const auto kl = static_cast<std::int64_t>(sels[p].language.size());
    for (std::size_t l = 0; l < out.keys.size(); ++l) {
      for (int which = 0; which < 2; ++which) {
        at::Tensor& t = which == 0 ? out.keys[l] : out.values[l];                 // (1 + 3P, H, N, D)
        const at::Tensor& mv = which == 0 ? mean_vis.keys[l] : mean_vis.values[l];   // (1, H, 1, D)
        const at::Tensor& ml = which == 0 ? mean_lang.keys[l] : mean_lang.values[l];
        for (int b : {row + kMinusVisual, row + kMinusBoth})
          if (kv > 0) t[b].index_copy_(1, iv, mv[0].expand({-1, kv, -1}));
        for (int b : {row + kMinusLanguage, row + kMinusBoth})
          if (kl > 0) t[b].index_copy_(1, il, ml[0].expand({-1, kl, -1}));
      }
    }
  }
  return out;
}

}  // namespace guard
