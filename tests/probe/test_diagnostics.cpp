#include <gtest/gtest.h>
#include <torch/torch.h>

#include <cmath>

#include "guard/core/analytic_head.h"
#include "guard/core/flow_sampler.h"
#include "guard/probe/ablation.h"
#include "guard/probe/counterfactual_probe.h"
#include "guard/probe/diagnostics.h"
#include "probe_fixtures.h"

TEST(Diagnostics, EntropyOfUniformOneHotAndRandomAttention) {
  const double eps = 1e-8;
  const int N = 17;
  EXPECT_NEAR(guard::attention_entropy(torch::full({3, 4, N}, 1.0 / N), eps), std::log(double(N)), 1e-6);
  auto one_hot = torch::zeros({2, 5, N});
  one_hot.select(2, 3).fill_(1.0);
  EXPECT_NEAR(guard::attention_entropy(one_hot, eps), 0.0, 1e-6);
  // Head averaging happens before the entropy: two heads one-hot on different
  // positions average to two equal halves -> log 2.
  auto two = torch::zeros({2, 1, N});
  two[0][0][1] = 1.0;
  two[1][0][5] = 1.0;
  EXPECT_NEAR(guard::attention_entropy(two, eps), std::log(2.0), 1e-6);
  // Property 6 on random distributions.
  auto gen = at::detail::createCPUGenerator(3);
  for (int r = 0; r < 50; ++r) {
    auto p = torch::softmax(3.0 * torch::randn({4, 6, N}, gen), -1);
    const double e = guard::attention_entropy(p, eps);
    EXPECT_GE(e, -1e-9);
    EXPECT_LE(e, std::log(double(N)) + 1e-9);
  }
  EXPECT_THROW(guard::attention_entropy(torch::zeros({4, N}), eps), std::invalid_argument);
}

TEST(Diagnostics, SBEGFromResponsesByHand) {
  guard::ProbeResponses r;
  r.r_plus = torch::tensor({{3.0, 0.0}, {0.0, 4.0}});   // norm 5
  r.r_vis = torch::tensor({{3.0, 1.0}, {0.0, 4.0}});    // diff 1
  r.r_lang = torch::tensor({{3.0, 0.0}, {2.0, 4.0}});   // diff 2
  r.r_both = torch::tensor({{0.0, 0.0}, {0.0, 0.0}});   // diff 5
  r.norm_plus = 5;
  r.diff_vis = 1;
  r.diff_lang = 2;
  r.diff_both = 5;
  r.attention = torch::full({2, 2, 4}, 0.25);
  const double eps = 1e-8;
  guard::ProbeWarnings w;
  auto d = guard::compute_diagnostics(r, eps, &w);
  EXPECT_NEAR(d.S, 5.0 / (5.0 + eps), 1e-12);
  EXPECT_NEAR(d.B, 1.0 / (2.0 + eps), 1e-12);
  EXPECT_NEAR(d.E, std::log(4.0), 1e-7);
  EXPECT_NEAR(d.G, d.S / (d.E + eps), 1e-12);
  EXPECT_EQ(w.total(), 0);
}

TEST(Diagnostics, ZeroNormsStayFiniteAndAreCounted) {
  guard::ProbeResponses r;
  r.norm_plus = 0;
  r.diff_vis = 0;
  r.diff_lang = 0;
  r.diff_both = 0;
  r.attention = torch::full({1, 1, 2}, 0.5);
  guard::ProbeWarnings w;
  auto d = guard::compute_diagnostics(r, 1e-8, &w);
  EXPECT_EQ(d.S, 0.0);
  EXPECT_EQ(d.B, 0.0);
  EXPECT_TRUE(std::isfinite(d.G));
  EXPECT_EQ(w.zero_response_norm, 1);
  EXPECT_EQ(w.zero_language_diff, 1);
  EXPECT_NE(w.summary().find("zero_response_norm=1"), std::string::npos);
}

TEST(Diagnostics, BatchedProbeEqualsFourSeparateCalls) {
  guard::AnalyticHead head({4, 3, 2, 5}, 51);
  auto cache = guard::testing::random_cache({}, 52);
  auto A = guard::sample_flow(head, cache, guard::gaussian_noise({1, 4, 3}, 53), 10);
  auto xi = guard::gaussian_noise({1, 4, 3}, 54);
  guard::Selection sel{{0, 5}, {12}};
  auto b4 = guard::counterfactual_batch(cache, sel);
  const double lp = 0.05;
  auto r = guard::counterfactual_probe(head, b4, A, xi, lp);
  auto n_tilde = (1 - lp) * A + lp * xi;
  auto t = torch::full({1}, lp);
  const at::Tensor* batched[4] = {&r.r_plus, &r.r_vis, &r.r_lang, &r.r_both};
  for (int b = 0; b < 4; ++b) {
    guard::AttentionTap tap;
    auto single = head.velocity(n_tilde, t, b4.select_batch(b), &tap)[0];
    EXPECT_TRUE(torch::allclose(*batched[b], single, 1e-5, 1e-6)) << "variant " << b;
    if (b == 0) EXPECT_TRUE(torch::allclose(r.attention, tap.probs[0], 1e-5, 1e-7));
  }
  EXPECT_NEAR(r.diff_both, (r.r_plus - r.r_both).norm().item<double>(), 1e-5);
  EXPECT_NEAR(r.norm_plus, r.r_plus.norm().item<double>(), 1e-5);
  EXPECT_GT(r.diff_vis, 0.0);
  EXPECT_GT(r.diff_lang, 0.0);
  // Ablating nothing changes nothing.
  auto none = guard::counterfactual_probe(head, guard::counterfactual_batch(cache, {}), A, xi, lp);
  EXPECT_EQ(none.diff_both, 0.0);
}

TEST(Diagnostics, ProbeInputInterpolatesChunkAndNoise) {
  auto A = torch::ones({1, 2, 2});
  auto xi = torch::full({1, 2, 2}, 3.0);
  EXPECT_TRUE(torch::allclose(guard::probe_input(A, xi, 0.25), torch::full({1, 2, 2}, 1.5)));
  EXPECT_THROW(guard::probe_input(A, torch::ones({1, 3, 2}), 0.1), std::invalid_argument);
}
