// Modality-balanced selection of cache positions (paper eq. 3): within each
// modality m, ceil(rho_m |M_m|) positions, chosen by saliency (top), at
// random (seeded), or as the least salient (the three modes of Table 2).
#pragma once

#include <ATen/core/Tensor.h>

#include <cstdint>
#include <random>
#include <vector>

#include "guard/core/kv_cache.h"
#include "guard/probe/config.h"

namespace guard {

// The selected set S = S_vis U S_lang, each in rank order (most salient first
// for top, least salient first for least, draw order for random).
struct Selection {
  std::vector<std::int64_t> visual;
  std::vector<std::int64_t> language;
};

// ceil(rho * n), computed so that exact products (0.1 * 50) are not rounded
// up by floating-point noise; 0 when n = 0.
std::int64_t selection_size(double rho, std::int64_t n);

// Selects selection_size(rho, |candidates|) of candidates by saliency (N).
// Ties are broken by the lower position. rng is required for kRandom.
std::vector<std::int64_t> select_positions(const at::Tensor& saliency,
                                           const std::vector<std::int64_t>& candidates, double rho,
                                           SelectionMode mode, std::mt19937_64* rng);

// Both modalities of cache with the config's rho and mode. Throws
// std::invalid_argument when a modality has no positions.
Selection select_salient(const at::Tensor& saliency, const KVCache& cache, const ProbeConfig& config,
                         std::mt19937_64* rng);

}  // namespace guard
