#include <gtest/gtest.h>
#include <torch/torch.h>

#include <cmath>

#include "guard/core/analytic_head.h"
#include "guard/core/flow_sampler.h"
#include "probe_fixtures.h"

namespace {

// v(x, t) = a x + b t: Euler steps have a closed form.
class AffineHead : public guard::FlowActionHead {
 public:
  AffineHead(double a, double b) : a_(a), b_(b) {}
  at::Tensor velocity(const at::Tensor& x, const at::Tensor& t, const guard::KVCache&, guard::AttentionTap*) override {
    ++calls;
    return a_ * x + b_ * t.view({-1, 1, 1});
  }
  std::int64_t chunk_size() const override { return 3; }
  std::int64_t action_dim() const override { return 2; }
  int calls = 0;

 private:
  double a_, b_;
};

}  // namespace

TEST(FlowSampler, StepTimesFollowLeRobotConvention) {
  EXPECT_DOUBLE_EQ(guard::flow_step_time(0, 10), 1.0);
  EXPECT_NEAR(guard::flow_step_time(9, 10), 0.1, 1e-15);
  EXPECT_NEAR(guard::flow_step_time(3, 4), 0.25, 1e-15);
}

TEST(FlowSampler, EulerMatchesClosedForm) {
  // x_{k+1} = x_k + dt (a x_k + b t_k), dt = -1/K, t_k = 1 - k/K.
  const double a = 0.7, b = -1.3;
  const int K = 7;
  AffineHead head(a, b);
  auto cache = guard::testing::random_cache({}, 1);
  auto noise = guard::gaussian_noise({1, 3, 2}, 5).to(torch::kDouble);
  auto out = guard::sample_flow(head, cache, noise, K);
  EXPECT_EQ(head.calls, K);
  auto x = noise.clone();
  for (int k = 0; k < K; ++k) {
    const double t = 1.0 - double(k) / K;
    x = x * (1.0 - a / K) - b * t / K;
  }
  EXPECT_TRUE(torch::allclose(out, x, 1e-12, 1e-12));
}

TEST(FlowSampler, GradStepsDoNotChangeTheResult) {
  guard::AnalyticHead head({4, 3, 2, 5}, 7);
  auto cache = guard::testing::random_cache({}, 2);
  auto noise = guard::gaussian_noise({1, 4, 3}, 9);
  auto plain = guard::sample_flow(head, cache, noise, 5, 0);
  EXPECT_FALSE(plain.requires_grad());
  auto leaves = cache.detached_leaves();
  for (int s = 1; s <= 5; ++s) {
    auto x = guard::sample_flow(head, leaves, noise, 5, s);
    EXPECT_TRUE(x.requires_grad());
    EXPECT_TRUE(torch::equal(x.detach(), plain)) << "grad steps " << s;
  }
}

TEST(FlowSampler, BadArgumentsGiveClearErrors) {
  AffineHead head(1, 0);
  auto cache = guard::testing::random_cache({}, 1);
  EXPECT_THROW(guard::sample_flow(head, cache, torch::zeros({1, 3, 2}), 0), std::invalid_argument);
  EXPECT_THROW(guard::sample_flow(head, cache, torch::zeros({1, 3, 2}), 3, 4), std::invalid_argument);
  try {
    guard::sample_flow(head, cache, torch::zeros({1, 4, 2}), 3);
    FAIL();
  } catch (const std::invalid_argument& e) {
    EXPECT_NE(std::string(e.what()).find("expected [1, 3, 2]"), std::string::npos) << e.what();
  }
}

TEST(FlowSampler, NoiseIsDeterministicPerSeed) {
  auto a = guard::gaussian_noise({2, 5, 3}, 42);
  auto b = guard::gaussian_noise({2, 5, 3}, 42);
  auto c = guard::gaussian_noise({2, 5, 3}, 43);
  EXPECT_TRUE(torch::equal(a, b));
  EXPECT_FALSE(torch::equal(a, c));
  EXPECT_NEAR(guard::gaussian_noise({20000}, 1).std().item<double>(), 1.0, 0.03);
}
