// Counterfactual caches by mean ablation (paper section 3.3, eq. 4): the
// selected positions of modality m get z_bar_m, the mean of the modality's
// keys and values, per layer and head. The state token and padding are never
// ablated.
#pragma once

#include <ATen/core/Tensor.h>

#include <cstdint>
#include <vector>

#include "guard/core/kv_cache.h"
#include "guard/probe/selection.h"

namespace guard {

// z_bar_m of every layer: keys and values (B, H_kv, 1, D), the mean over
// `positions` (the modality set M_m, non-empty).
struct ModalityMean {
  std::vector<at::Tensor> keys;    // L x (B, H_kv, 1, D)
  std::vector<at::Tensor> values;  // L x (B, H_kv, 1, D)
};

// Returns z_bar over positions (throws on an empty set).
ModalityMean modality_mean(const KVCache& cache, const std::vector<std::int64_t>& positions);

// Returns a copy of cache whose `targets` positions hold mean's keys/values.
KVCache mean_ablate(const KVCache& cache, const std::vector<std::int64_t>& targets, const ModalityMean& mean);

// Index of each variant in the counterfactual batch.
enum ProbeVariant : int { kOriginal = 0, kMinusVisual = 1, kMinusLanguage = 2, kMinusBoth = 3 };

// The batch-4 cache [Z, Z^-vis, Z^-lang, Z^-both] from a batch-1 cache and
// the selection; only visual/language positions in sel are touched.
KVCache counterfactual_batch(const KVCache& cache, const Selection& sel);
// The same for P selections in one cache of batch 1 + 3P: [Z, then Z^-vis,
// Z^-lang, Z^-both of each selection]; P = 1 is counterfactual_batch(cache, sels[0]).
KVCache counterfactual_batch_many(const KVCache& cache, const std::vector<Selection>& sels);

}  // namespace guard
