// Saliency g_i = ||dPhi/dz_i|| against a hand-derived gradient of the analytic
// head and against central finite differences through the whole Euler chain.
#include <gtest/gtest.h>
#include <torch/torch.h>

#include <cmath>

#include "guard/core/analytic_head.h"
#include "guard/core/flow_sampler.h"
#include "guard/probe/saliency.h"
#include "probe_fixtures.h"

using guard::AnalyticHead;
using guard::KVCache;

namespace {

guard::testing::CacheLayout double_layout() {
  guard::testing::CacheLayout l;
  l.dtype = at::kDouble;
  return l;
}

// Gradient of Phi(x + dt v(x, t)) with respect to the last layer's keys and
// values, derived by hand (chain rule through the linear maps, the weighted
// sum of values and the softmax), returned as g_i (N).
at::Tensor closed_form_saliency(AnalyticHead& head, const KVCache& cache, const at::Tensor& x, double t, double dt) {
  torch::NoGradGuard ng;
  const auto& cfg = head.config();
  const double D = static_cast<double>(cfg.head_dim);
  const auto wq = head.wq().to(torch::kDouble), wt = head.wt().to(torch::kDouble);
  const auto wo = head.wo().to(torch::kDouble);
  guard::AttentionTap tap;
  auto v = head.velocity(x, torch::full({1}, t, x.options()), cache, &tap);
  auto A = x + dt * v;                       // (1, H, A)
  auto u = (A / A.norm())[0];                // (H, A) dPhi/dA
  auto dv = dt * u;                          // (H, A) dPhi/dv
  auto d_oflat = torch::matmul(dv, wo);      // (H, Hh*D)
  auto d_o = d_oflat.view({cfg.chunk_size, cfg.n_heads, cfg.head_dim}).permute({1, 0, 2});  // (Hh, H, D)
  auto P = tap.probs[0];                     // (Hh, H, N)
  auto K = cache.keys.back()[0];             // (Hh, N, D)
  auto V = cache.values.back()[0];
  auto dV = torch::einsum("hji,hjd->hid", {P, d_o});
  auto dP = torch::einsum("hjd,hid->hji", {d_o, V});
  auto dlogit = P * (dP - (P * dP).sum(-1, true));
  auto q = torch::einsum("hda,ja->hjd", {wq, x[0]}) + t * wt.unsqueeze(1);  // (Hh, H, D)
  auto dK = torch::einsum("hji,hjd->hid", {dlogit, q}) / std::sqrt(D);
  return (dK.pow(2).sum(at::IntArrayRef{0, 2}) + dV.pow(2).sum(at::IntArrayRef{0, 2})).sqrt();
}

double phi(AnalyticHead& head, const KVCache& cache, const at::Tensor& noise, int K) {
  return guard::sample_flow(head, cache, noise, K).norm().item<double>();
}

}  // namespace

TEST(Saliency, OneStepEqualsHandDerivedGradient) {
  AnalyticHead head({4, 3, 2, 5}, 11);
  auto cache = guard::testing::random_cache(double_layout(), 12);
  auto noise = guard::gaussian_noise({1, 4, 3}, 13).to(torch::kDouble);
  auto pass = guard::saliency_pass(head, cache, noise, 1, 1, nullptr);
  auto expected = closed_form_saliency(head, cache, noise, 1.0, -1.0);
  ASSERT_EQ(pass.saliency.numel(), cache.n_positions());
  EXPECT_TRUE(torch::allclose(pass.saliency.to(torch::kDouble), expected, 1e-10, 1e-12))
      << pass.saliency << "\n" << expected;
  // Padding is never attended, so its saliency is exactly 0; real positions are not.
  EXPECT_EQ(pass.saliency[19].item<double>(), 0.0);
  EXPECT_EQ(pass.saliency[20].item<double>(), 0.0);
  EXPECT_GT(pass.saliency.narrow(0, 0, 19).min().item<double>(), 0.0);
}

TEST(Saliency, LastStepOnlyEqualsHandDerivedGradientAtTheLastState) {
  const int K = 4;
  AnalyticHead head({4, 3, 2, 5}, 21);
  auto cache = guard::testing::random_cache(double_layout(), 22);
  auto noise = guard::gaussian_noise({1, 4, 3}, 23).to(torch::kDouble);
  auto pass = guard::saliency_pass(head, cache, noise, K, 1, nullptr);
  // The state entering the last step of the K-step schedule.
  auto x_last = noise.clone();
  for (int k = 0; k < K - 1; ++k) {
    auto t = torch::full({1}, guard::flow_step_time(k, K), noise.options());
    x_last = x_last - (1.0 / K) * head.velocity(x_last, t, cache, nullptr);
  }
  auto expected = closed_form_saliency(head, cache, x_last, 1.0 / K, -1.0 / K);
  EXPECT_TRUE(torch::allclose(pass.saliency.to(torch::kDouble), expected, 1e-10, 1e-12));
  EXPECT_TRUE(torch::equal(pass.actions, guard::sample_flow(head, cache, noise, K)));
}

TEST(Saliency, FullChainEqualsCentralFiniteDifferences) {
  const int K = 3;
  AnalyticHead head({4, 3, 2, 5}, 31);
  auto cache = guard::testing::random_cache(double_layout(), 32);
  auto noise = guard::gaussian_noise({1, 4, 3}, 33).to(torch::kDouble);
  auto pass = guard::saliency_pass(head, cache, noise, K, K, nullptr);
  const double h = 1e-6;
  for (std::int64_t i = 0; i < cache.n_positions(); ++i) {
    double sq = 0;
    for (std::size_t l = 0; l < cache.keys.size(); ++l) {
      for (auto* tensors : {&cache.keys, &cache.values}) {
        for (int hh = 0; hh < 2; ++hh) {
          for (int d = 0; d < 5; ++d) {
            auto plus = cache.clone(), minus = cache.clone();
            (*(tensors == &cache.keys ? &plus.keys : &plus.values))[l][0][hh][i][d] += h;
            (*(tensors == &cache.keys ? &minus.keys : &minus.values))[l][0][hh][i][d] -= h;
            const double g = (phi(head, plus, noise, K) - phi(head, minus, noise, K)) / (2 * h);
            sq += g * g;
          }
        }
      }
    }
    EXPECT_NEAR(pass.saliency[i].item<double>(), std::sqrt(sq), 1e-6 * (1 + std::sqrt(sq))) << "position " << i;
  }
}

TEST(Saliency, ParametersGetNoGradientAndActionsMatchPlainSampling) {
  AnalyticHead head({4, 3, 2, 5}, 41);
  auto cache = guard::testing::random_cache({}, 42);
  auto noise = guard::gaussian_noise({1, 4, 3}, 43);
  auto pass = guard::saliency_pass(head, cache, noise, 6, 6, nullptr);
  EXPECT_FALSE(head.wq().requires_grad());
  EXPECT_FALSE(head.wq().grad().defined());
  EXPECT_FALSE(cache.keys[0].requires_grad());  // the input cache is untouched
  EXPECT_TRUE(torch::equal(pass.actions, guard::sample_flow(head, cache, noise, 6)));
  // Same inputs, same saliency, bit for bit.
  auto again = guard::saliency_pass(head, cache, noise, 6, 6, nullptr).saliency;
  EXPECT_TRUE(torch::equal(again, pass.saliency));
}

TEST(Saliency, PositionNormCombinesLayersHeadsKeysAndValues) {
  auto gk = std::vector<at::Tensor>{torch::zeros({1, 2, 3, 2}), torch::zeros({1, 2, 3, 2})};
  auto gv = std::vector<at::Tensor>{torch::zeros({1, 2, 3, 2}), torch::zeros({1, 2, 3, 2})};
  gk[0][0][1][0][0] = 3.0;  // position 0: 3 (layer 0 key) and 4 (layer 1 value) -> 5
  gv[1][0][0][0][1] = 4.0;
  gk[1][0][0][2][1] = 1.0;  // position 2: 1, 2, 2 -> 3
  gv[0][0][1][2][0] = 2.0;
  gv[1][0][1][2][1] = 2.0;
  auto g = guard::position_saliency(gk, gv);
  EXPECT_FLOAT_EQ(g[0].item<float>(), 5.0f);
  EXPECT_FLOAT_EQ(g[1].item<float>(), 0.0f);
  EXPECT_FLOAT_EQ(g[2].item<float>(), 3.0f);
}

TEST(Saliency, BadArguments) {
  AnalyticHead head({4, 3, 2, 5}, 1);
  auto cache = guard::testing::random_cache({}, 2);
  auto noise = guard::gaussian_noise({1, 4, 3}, 3);
  EXPECT_THROW(guard::saliency_pass(head, cache, noise, 3, 0, nullptr), std::invalid_argument);
  EXPECT_THROW(guard::saliency_pass(head, cache.repeat_batch(2), noise, 3, 3, nullptr), std::invalid_argument);
}
