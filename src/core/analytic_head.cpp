#include "guard/core/analytic_head.h"

#include <ATen/CPUGeneratorImpl.h>
#include <torch/torch.h>

#include <cmath>
#include <limits>
#include <sstream>
#include <stdexcept>

namespace guard {

AnalyticHead::AnalyticHead(const AnalyticHeadConfig& config, std::uint64_t seed) : config_(config) {
  auto gen = at::detail::createCPUGenerator(seed);
  const auto Hh = config.n_heads, D = config.head_dim, A = config.action_dim;
  wq_ = torch::randn({Hh, D, A}, gen) * (1.0 / std::sqrt(static_cast<double>(A)));
  wt_ = torch::randn({Hh, D}, gen);
  wo_ = torch::randn({A, Hh * D}, gen) * (1.0 / std::sqrt(static_cast<double>(Hh * D)));
  wx_ = torch::randn({A, A}, gen) * (0.5 / std::sqrt(static_cast<double>(A)));
}

at::Tensor AnalyticHead::velocity(const at::Tensor& x_t, const at::Tensor& t, const KVCache& cache,
                                  AttentionTap* tap) {
  const auto B = x_t.size(0);
  if (cache.n_kv_heads() != config_.n_heads || cache.head_dim() != config_.head_dim) {
    std::ostringstream os;
    os << "AnalyticHead: cache has " << cache.n_kv_heads() << " heads of dim " << cache.head_dim()
       << ", expected " << config_.n_heads << " of dim " << config_.head_dim;
    throw std::invalid_argument(os.str());
  }
  // Weights follow the input dtype, so tests can run the head in float64.
  const auto wq = wq_.to(x_t.scalar_type()), wt = wt_.to(x_t.scalar_type());
  const auto wo = wo_.to(x_t.scalar_type()), wx = wx_.to(x_t.scalar_type());
  const auto& K = cache.keys.back();    // (B, Hh, N, D)
  const auto& V = cache.values.back();  // (B, Hh, N, D)
  // q: (B, Hh, H, D)
  auto q = torch::einsum("hda,bja->bhjd", {wq, x_t}) + t.view({B, 1, 1, 1}).to(x_t.scalar_type()) * wt.view({1, config_.n_heads, 1, config_.head_dim});
  auto logits = torch::matmul(q, K.transpose(2, 3)) / std::sqrt(static_cast<double>(config_.head_dim));  // (B, Hh, H, N)
  auto pad = ~cache.attend_mask();  // (N)
  logits = logits.masked_fill(pad.view({1, 1, 1, -1}), -std::numeric_limits<float>::infinity());
  auto probs = torch::softmax(logits, -1);
  if (tap) tap->probs = probs;
  auto o = torch::matmul(probs, V);                                   // (B, Hh, H, D)
  auto o_flat = o.permute({0, 2, 1, 3}).reshape({B, config_.chunk_size, -1});  // (B, H, Hh*D)
  return torch::matmul(o_flat, wo.t()) + torch::matmul(x_t, wx.t());
}

}  // namespace guard
