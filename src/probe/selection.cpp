#include "guard/probe/selection.h"

#include <torch/torch.h>

#include <algorithm>
#include <cmath>
#include <numeric>
#include <sstream>
#include <stdexcept>

namespace guard {

std::int64_t selection_size(double rho, std::int64_t n) {
  if (n <= 0) return 0;
  const double x = rho * static_cast<double>(n);
  // Guard against 0.1 * 30 = 3.0000000000000004 becoming 4.
  const double r = std::round(x);
  std::int64_t k = std::abs(x - r) < 1e-9 ? static_cast<std::int64_t>(r)
                                          : static_cast<std::int64_t>(std::ceil(x));
  return std::clamp<std::int64_t>(k, 1, n);
}

std::vector<std::int64_t> select_positions(const at::Tensor& saliency,
                                           const std::vector<std::int64_t>& candidates, double rho,
                                           SelectionMode mode, std::mt19937_64* rng) {
  const auto n = static_cast<std::int64_t>(candidates.size());
  const std::int64_t k = selection_size(rho, n);
  std::vector<std::int64_t> order = candidates;
  if (mode == SelectionMode::kRandom) {
    if (!rng) throw std::invalid_argument("select_positions: random selection needs a generator");
    // Partial Fisher-Yates: the first k entries are a uniform random k-subset.
    for (std::int64_t i = 0; i < k; ++i) {
      const auto j = i + static_cast<std::int64_t>((*rng)() % static_cast<std::uint64_t>(n - i));
      std::swap(order[i], order[j]);
    }
    order.resize(k);
    return order;
  }
  auto g = saliency.to(torch::kDouble).contiguous();
  const double* s = g.data_ptr<double>();
  for (auto i : candidates) {
    if (i < 0 || i >= g.numel()) {
      std::ostringstream os;
      os << "select_positions: candidate position " << i << " outside the saliency vector of " << g.numel();
      throw std::invalid_argument(os.str());
    }
  }
  const bool top = mode == SelectionMode::kTop;
  std::stable_sort(order.begin(), order.end(), [&](std::int64_t a, std::int64_t b) {
    return top ? s[a] > s[b] : s[a] < s[b];
  });
  order.resize(k);
  return order;
}

Selection select_salient(const at::Tensor& saliency, const KVCache& cache, const ProbeConfig& config,
                         std::mt19937_64* rng) {
  const auto vis = cache.positions(TokenKind::kVisual);
  const auto lang = cache.positions(TokenKind::kLanguage);
  if (vis.empty()) throw std::invalid_argument("guard probe: the cache has no visual positions (M_vis is empty)");
  if (lang.empty()) throw std::invalid_argument("guard probe: the cache has no language positions (M_lang is empty)");
  Selection sel;
  sel.visual = select_positions(saliency, vis, config.rho_vis, config.selection, rng);
  sel.language = select_positions(saliency, lang, config.rho_lang, config.selection, rng);
  return sel;
}

}  // namespace guard
