// Tests of the analytic FLOP counter (the paper's per-generation figures) and
// of the overhead timing function's invariants (no timing assertions).
#include <gtest/gtest.h>
#include <torch/torch.h>

#include "guard/policies/smolvla/flops.h"
#include "guard/policies/smolvla/overhead.h"

using namespace guard::smolvla;

TEST(SmolvlaFlops, RealSmolvlaIs0598TeraflopsWithTwoCameras) {
  const auto f = smolvla_flops(SmolVLAConfig::smolvla_base(2), 48);
  EXPECT_EQ(f.prefix_positions, 177);
  EXPECT_NEAR(f.generation() / 1e12, 0.598, 0.598 * 0.01) << describe(f);
  EXPECT_NEAR(f.vision / 1e9, 431, 431 * 0.01);
  EXPECT_NEAR(f.prefix / 1e9, 58, 58 * 0.02);
  EXPECT_NEAR(f.expert_step / 1e9, 11.0, 11.0 * 0.01);
  // Three cameras: the notes' 0.840 TF.
  EXPECT_NEAR(smolvla_flops(SmolVLAConfig::smolvla_base(3), 48).generation() / 1e12, 0.840, 0.840 * 0.01);
}

TEST(SmolvlaFlops, Pi0CrossCheckIs4379Teraflops) {
  const auto f = pi0_flops(3, 48);
  EXPECT_EQ(f.prefix_positions, 816);
  EXPECT_NEAR(f.generation() / 1e12, 4.379, 4.379 * 0.01) << describe(f);
  EXPECT_NEAR(f.vision / 1e9, 660, 660 * 0.01);
  EXPECT_NEAR(f.expert_step / 1e9, 38.6, 38.6 * 0.01);
}

TEST(SmolvlaFlops, StagesScaleAsTheShapesSay) {
  const auto one = smolvla_flops(SmolVLAConfig::smolvla_base(1), 48);
  const auto two = smolvla_flops(SmolVLAConfig::smolvla_base(2), 48);
  EXPECT_NEAR(two.vision, 2 * one.vision, 1e-6 * two.vision);  // vision is per camera
  // Fewer saliency steps: the backward shrinks proportionally, the probe not at all.
  const auto all = smolvla_flops(SmolVLAConfig::smolvla_base(2), 48, 0);
  const auto last = smolvla_flops(SmolVLAConfig::smolvla_base(2), 48, 1);
  EXPECT_NEAR(all.saliency_backward, 10 * last.saliency_backward, 1e-6 * all.saliency_backward);
  EXPECT_EQ(all.probe, last.probe);
  EXPECT_GT(all.ratio(), 1.0);
  EXPECT_LT(last.ratio(), all.ratio());
  // Closed form of one expert step with a single cross layer of width W, no MLP reuse.
  SmolVLAConfig c = SmolVLAConfig::tiny();
  c.expert.n_layers = c.prefix.text.n_layers = 1;
  c.expert.self_attn_every_n_layers = 0;  // the one layer is cross-attention
  const auto f = smolvla_flops(c, 8);
  const double H = 6, W = 48, A = 8, Q = 64, KV = 32, M = 96, N = 2 * 4 + 8 + 1;
  const double macs = H * (A * W + 2 * W * W + W * W + W * A) + 2 * H * W * Q + 2 * N * KV * KV + 2 * H * N * Q + 3 * H * W * M;
  EXPECT_DOUBLE_EQ(f.expert_step, 2 * macs);
}

TEST(SmolvlaOverhead, GuardDoesNotChangeTheActions) {
  const auto c = SmolVLAConfig::tiny();
  SmolVLA policy(c, 3);
  auto in = random_prefix_inputs(c, 5, 4);
  guard::ProbeConfig probe;
  probe.rho_vis = probe.rho_lang = 0.5;
  probe.calib_start = 0;
  probe.calib_end = 1;
  const auto t = time_action_generation(policy, in, probe, 1, 5);
  EXPECT_LT(t.chunk_max_abs_diff, 1e-5);
  EXPECT_GT(t.plain_ms, 0.0);
  EXPECT_GT(t.guard_ms, 0.0);
  EXPECT_DOUBLE_EQ(t.flop_ratio, t.flops.ratio());
  EXPECT_EQ(t.flops.prefix_positions, 2 * 4 + c.tokenizer_max_length + 1);
}
