// Pi0's FLOP counter from its config: 4.379 TF at the real dimensions (3
// cameras, prefix 816; the GUARD paper's figure and the notes' stage split),
// GUARD's saliency and probe shares pinned, and a tiny
// config counted by hand. Parameter counts: config formula == built model.
#include <gtest/gtest.h>

#include "guard/policies/pi0/flops.h"
#include "guard/policies/pi0/policy.h"

using namespace guard::pi0;

TEST(Pi0Flops, RealDimensionsGiveThePapersFigure) {
  const auto f = pi0_flops(Pi0Config::pi0_base(3));
  EXPECT_EQ(f.prefix_positions, 816);
  EXPECT_NEAR(f.vision / 1e9, 660, 1.0);
  EXPECT_NEAR(f.prefix / 1e9, 3333, 1.0);
  EXPECT_NEAR(f.expert_step / 1e9, 38.6, 0.1);
  EXPECT_EQ(f.n_steps, 10);
  EXPECT_NEAR(f.generation() / 1e12, 4.379, 0.0005);
  // GUARD's share at the real size (the count the hard-coded smolvla::pi0_flops gave before it
  // became this function at pi0_base): full-chain saliency 451.2 GF, 4 probe copies 154.4 GF.
  EXPECT_NEAR(f.saliency_backward / 1e9, 451.2, 0.1);
  EXPECT_NEAR(f.probe / 1e9, 154.4, 0.1);
  EXPECT_NEAR(f.ratio(), 1.138, 0.0005);
  const auto g = guard::smolvla::pi0_flops(3);  // the SmolVLA-side name of the same count
  EXPECT_EQ(f.generation(), g.generation());
  std::printf("%s\n", guard::smolvla::describe(f).c_str());
}

TEST(Pi0Flops, TinyConfigByHand) {
  auto c = Pi0Config::tiny();  // 2 cameras of 4 patches, Dv 24, text 32 (4x8 q, 1x8 kv, mlp 48), expert 24 (2x8 q, mlp 40)
  const auto f = pi0_flops(c);
  const double P = 4, Dv = 24;
  const double vit = P * Dv * 3 * 8 * 8 + 2 * (4 * P * Dv * Dv + 2 * P * P * Dv + 2 * P * Dv * 40);
  EXPECT_DOUBLE_EQ(f.vision, 2 * 2 * (vit + P * Dv * 32));
  const double N = 2 * 4 + 6;
  const double text_layer = N * 32 * 32 * 2 + N * 32 * 8 * 2 + 2 * N * N * 32 + 3 * N * 32 * 48;
  EXPECT_DOUBLE_EQ(f.prefix, 2 * 2 * text_layer);
  const double S = 6, H = 5, W = 24, A = 6;
  const double ex_layer = S * W * 16 * 2 + S * W * 8 * 2 + 2 * S * (N + S) * 16 + 3 * S * W * 40;
  EXPECT_DOUBLE_EQ(f.expert_step, 2 * (8 * W + H * (A * W + 3 * W * W + W * A) + 2 * ex_layer));
}

TEST(Pi0Flops, ParameterCountFormulaMatchesTheModel) {
  const auto c = Pi0Config::tiny();
  Pi0 p(c, 1);
  const auto n = pi0_parameter_count(c);
  EXPECT_EQ(n.total(), p.parameter_count());
  EXPECT_EQ(n.vision + n.projector + n.text, p.prefix().parameter_count());
  const auto real = pi0_parameter_count(Pi0Config::pi0_base(3)).total();
  std::printf("pi0_base parameters: %.3f B (float32 %.1f GB)\n", real / 1e9, real * 4 / 1e9);
  EXPECT_GT(real, 3.2e9);
  EXPECT_LT(real, 3.6e9);
}
