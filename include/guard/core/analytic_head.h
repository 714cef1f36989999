// A one-layer cross-attention flow head small enough to differentiate by
// hand: the reference head of the tests and of the documentation examples.
//
//   q_h   = Wq_h x_j + t wt_h            (per action token j, per head h)
//   P_hji = softmax_i(q_h . k_hi / sqrt(D))  over non-padding positions i
//   o_hj  = sum_i P_hji v_hi
//   v(x,t)_j = Wo [o_1j; ...; o_Hj] + Wx x_j
//
// It reads only the LAST cache layer (earlier layers get zero gradient).
// Weights are cast to the input's dtype, so it also runs in float64.
#pragma once

#include <ATen/core/Tensor.h>

#include <cstdint>

#include "guard/core/action_head.h"

namespace guard {

struct AnalyticHeadConfig {
  std::int64_t chunk_size = 4;   // H
  std::int64_t action_dim = 3;   // A
  std::int64_t n_heads = 2;      // must equal the cache's H_kv
  std::int64_t head_dim = 5;     // D, must equal the cache's D
  std::int64_t executed_action_dim = 0;  // leading dims the policy executes, 1..A (0 = all A)
};

class AnalyticHead : public FlowActionHead {
 public:
  // Random weights from seed (scaled so attention is neither uniform nor one-hot).
  AnalyticHead(const AnalyticHeadConfig& config, std::uint64_t seed);

  at::Tensor velocity(const at::Tensor& x_t, const at::Tensor& t, const KVCache& cache,
                      AttentionTap* tap) override;
  std::int64_t chunk_size() const override { return config_.chunk_size; }
  std::int64_t action_dim() const override { return config_.action_dim; }
  std::int64_t executed_action_dim() const override {
    return config_.executed_action_dim > 0 ? config_.executed_action_dim : config_.action_dim;
  }

  const AnalyticHeadConfig& config() const { return config_; }
  at::Tensor wq() const { return wq_; }  // (n_heads, D, A)
  at::Tensor wt() const { return wt_; }  // (n_heads, D)
  at::Tensor wo() const { return wo_; }  // (A, n_heads * D)
  at::Tensor wx() const { return wx_; }  // (A, A)

 private:
  AnalyticHeadConfig config_;
  at::Tensor wq_, wt_, wo_, wx_;
};

}  // namespace guard
