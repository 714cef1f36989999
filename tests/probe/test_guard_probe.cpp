// The probe end to end on the analytic head: the 7-vector, determinism,
// shared saliency passes, and the handling of bad input.
#include <gtest/gtest.h>
#include <torch/torch.h>

#include <cmath>
#include <memory>

#include "guard/core/analytic_head.h"
#include "guard/core/flow_sampler.h"
#include "guard/probe/ablation.h"
#include "guard/probe/guard_probe.h"
#include "probe_fixtures.h"

namespace {

guard::ProbeConfig small_config() {
  guard::ProbeConfig c;
  c.calib_start = 2;
  c.calib_end = 4;
  c.n_flow_steps = 5;
  c.rho_vis = 0.25;
  c.rho_lang = 0.34;
  return c;
}

// Runs an episode of n steps with slowly drifting caches; returns the steps.
std::vector<guard::ProbeStep> run_episode(guard::GuardProbe& probe, guard::FlowActionHead& head, int n,
                                          std::uint64_t seed) {
  probe.reset(seed);
  std::vector<guard::ProbeStep> out;
  for (int t = 0; t < n; ++t) {
    auto cache = guard::testing::random_cache({}, 1000 * seed + t);
    auto noise = guard::gaussian_noise({1, 4, 3}, 7 * seed + t);
    out.push_back(probe.step(head, cache, noise));
  }
  return out;
}

// A head whose velocity is 0 everywhere (its attention is uniform).
class ZeroHead : public guard::FlowActionHead {
 public:
  at::Tensor velocity(const at::Tensor& x, const at::Tensor&, const guard::KVCache& cache, guard::AttentionTap* tap) override {
    if (tap) tap->probs = torch::full({x.size(0), 1, 4, cache.n_positions()}, 1.0 / cache.n_positions());
    return torch::zeros_like(x);
  }
  std::int64_t chunk_size() const override { return 4; }
  std::int64_t action_dim() const override { return 3; }
};

// The analytic head on the first 3 of 3 + P action dimensions, and padding
// dimensions whose velocity depends on the cache and on the padded input with
// weight `junk`: a policy's untrained padding. The padding never feeds back into
// the executed dimensions, so with executed_action_dim() = 3 nothing GUARD
// measures may depend on `junk`.
class PaddedHead : public guard::FlowActionHead {
 public:
  PaddedHead(std::uint64_t seed, double junk, bool executed_only)
      : inner_({4, 3, 2, 5}, seed), junk_(junk), executed_only_(executed_only) {}
  at::Tensor velocity(const at::Tensor& x, const at::Tensor& t, const guard::KVCache& cache, guard::AttentionTap* tap) override {
    auto real = inner_.velocity(x.narrow(-1, 0, 3), t, cache, tap);
    const auto B = x.size(0);
    auto from_cache = cache.values.back().pow(2).mean({1, 2, 3}).view({B, 1, 1}) + cache.keys.back().mean({1, 2, 3}).view({B, 1, 1});
    auto pad = junk_ * (from_cache * torch::ones({B, 4, kPad}, x.options()) + 3.0 * x.narrow(-1, 3, kPad));
    return torch::cat({real, pad}, -1);
  }
  std::int64_t chunk_size() const override { return 4; }
  std::int64_t action_dim() const override { return 3 + kPad; }
  std::int64_t executed_action_dim() const override { return executed_only_ ? 3 : 3 + kPad; }
  static constexpr std::int64_t kPad = 5;

 private:
  guard::AnalyticHead inner_;
  double junk_;
  bool executed_only_;
};

}  // namespace

// The probe runs on the executed action: Phi, the saliency, the executed chunk's
// first dimensions and every diagnostic are the same whatever the padding does;
// measured over the padded tensor (executed_action_dim = A) they are not.
TEST(GuardProbe, PaddingDimensionsCannotChangePhiSOrB) {
  auto cfg = small_config();
  PaddedHead quiet(131, 0.0, true), loud(131, 40.0, true), loud_all(131, 40.0, false);
  guard::GuardProbe pq(cfg), pl(cfg), pa(cfg);
  for (auto* p : {&pq, &pl, &pa}) p->reset(9);
  double max_s_gap_all = 0;
  for (int t = 0; t < 6; ++t) {
    auto cache = guard::testing::random_cache({}, 700 + t);
    auto noise = guard::gaussian_noise({1, 4, 3 + PaddedHead::kPad}, 800 + t);
    guard::SaliencyPass q, l, a;
    const auto sq = pq.step(quiet, cache, noise, &q);
    const auto sl = pl.step(loud, cache, noise, &l);
    const auto sa = pa.step(loud_all, cache, noise, &a);
    ASSERT_TRUE(sq.ok && sl.ok && sa.ok);
    // the executed dims of the chunk do not depend on the padding; the padding does differ
    EXPECT_TRUE(torch::allclose(q.actions.narrow(-1, 0, 3), l.actions.narrow(-1, 0, 3), 0, 1e-6));
    EXPECT_GT((q.actions.narrow(-1, 3, PaddedHead::kPad) - l.actions.narrow(-1, 3, PaddedHead::kPad)).abs().max().item<double>(), 1.0);
    // Phi's gradient (the saliency) and the selection it makes are unchanged
    EXPECT_TRUE(torch::allclose(q.saliency, l.saliency, 1e-5, 1e-7)) << "step " << t;
    EXPECT_EQ(sq.selection.visual, sl.selection.visual);
    EXPECT_EQ(sq.selection.language, sl.selection.language);
    const auto fq = sq.features(), fl = sl.features();
    for (int k = 0; k < 7; ++k) EXPECT_NEAR(fq[k], fl[k], 1e-5 * (1 + std::abs(fq[k]))) << "feature " << k << " step " << t;
    EXPECT_NEAR(sq.norm_plus, sl.norm_plus, 1e-6 * (1 + sq.norm_plus));
    max_s_gap_all = std::max(max_s_gap_all, std::abs(sa.S - sq.S) / (std::abs(sq.S) + 1e-12));
  }
  // Over the padded tensor the same rollout measures the padding (the bug this guards against).
  EXPECT_GT(max_s_gap_all, 0.1);
  // the executed part of a tensor is checked
  EXPECT_THROW(guard::executed_actions(quiet, torch::zeros({1, 4, 3})), std::invalid_argument);
  EXPECT_EQ(guard::executed_actions(quiet, torch::zeros({1, 4, 8})).size(-1), 3);
}

TEST(GuardProbe, StepMatchesItsPartsComputedByHand) {
  guard::AnalyticHead head({4, 3, 2, 5}, 61);
  auto cfg = small_config();
  guard::GuardProbe probe(cfg);
  probe.reset(3);
  auto cache = guard::testing::random_cache({}, 62);
  auto noise = guard::gaussian_noise({1, 4, 3}, 63);
  guard::SaliencyPass pass;
  auto s = probe.step(head, cache, noise, &pass);
  ASSERT_TRUE(s.ok) << s.error;
  EXPECT_EQ(s.t, 0);
  // The executed chunk is plain sampling.
  EXPECT_TRUE(torch::equal(pass.actions, guard::sample_flow(head, cache, noise, cfg.n_flow_steps)));
  // Selection sizes: ceil(0.25 * 12) = 3 visual, ceil(0.34 * 6) = 3 language (2.04 -> 3).
  ASSERT_EQ(s.selection.visual.size(), 3u);
  ASSERT_EQ(s.selection.language.size(), 3u);
  // Recompute S, B, E from the parts.
  auto b4 = guard::counterfactual_batch(cache, s.selection);
  auto r = guard::counterfactual_probe(head, b4, pass.actions, probe.probe_noise(), cfg.lambda_p);
  EXPECT_NEAR(s.S, r.diff_both / (r.norm_plus + cfg.eps), 1e-9);
  EXPECT_NEAR(s.B, r.diff_vis / (r.diff_lang + cfg.eps), 1e-9);
  EXPECT_NEAR(s.E, guard::attention_entropy(r.attention, cfg.eps), 1e-9);
  EXPECT_NEAR(s.G, s.S / (s.E + cfg.eps), 1e-9);
  EXPECT_GE(s.E, 0.0);
  EXPECT_LE(s.E, std::log(19.0) + 1e-9);  // 19 attendable positions
  EXPECT_EQ(s.c, 1);
  auto x = s.features();
  EXPECT_EQ(x[0], s.S);
  EXPECT_EQ(x[4], s.theta);
  EXPECT_EQ(x[guard::kGuardFeatureC], 1.0);
  EXPECT_EQ(x[guard::kGuardFeatureB], 0.0);
}

TEST(GuardProbe, SameSeedGivesIdenticalDiagnostics) {
  guard::AnalyticHead head({4, 3, 2, 5}, 71);
  for (auto mode : {guard::SelectionMode::kTop, guard::SelectionMode::kRandom}) {
    auto cfg = small_config();
    cfg.selection = mode;
    guard::GuardProbe a(cfg), b(cfg);
    auto ea = run_episode(a, head, 8, 5);
    auto eb = run_episode(b, head, 8, 5);
    auto ea2 = run_episode(a, head, 8, 5);  // reset really resets
    for (int t = 0; t < 8; ++t) {
      EXPECT_EQ(ea[t].features(), eb[t].features());
      EXPECT_EQ(ea[t].features(), ea2[t].features());
      EXPECT_EQ(ea[t].selection.visual, eb[t].selection.visual);
    }
    // Another episode seed draws another probe noise.
    auto ec = run_episode(a, head, 8, 6);
    EXPECT_NE(ea[0].S, ec[0].S);
  }
}

TEST(GuardProbe, CalibrationRunsThroughTheEpisode) {
  guard::AnalyticHead head({4, 3, 2, 5}, 81);
  auto cfg = small_config();
  guard::GuardProbe probe(cfg);
  auto steps = run_episode(probe, head, 12, 9);
  double C = 0;
  for (int t = 2; t <= 4; ++t) C += steps[t].S * std::pow(steps[t].E + cfg.eps, cfg.gamma) / 3;
  EXPECT_NEAR(probe.calibration().constant(), C, 1e-12);
  for (int t = 0; t < 12; ++t) {
    EXPECT_EQ(steps[t].t, t);
    EXPECT_EQ(steps[t].c, t <= 4 ? 1 : 0);
    if (t > 4) {
      EXPECT_NEAR(steps[t].theta, cfg.mu * C / std::pow(steps[t].E + cfg.eps, cfg.gamma), 1e-12);
      EXPECT_EQ(steps[t].b, steps[t].S < steps[t].theta ? 1 : 0);
    } else {
      EXPECT_EQ(steps[t].b, 0);
    }
  }
}

TEST(GuardProbe, VariantsShareOneSaliencyPass) {
  guard::AnalyticHead head({4, 3, 2, 5}, 91);
  auto cache = guard::testing::random_cache({}, 92);
  auto noise = guard::gaussian_noise({1, 4, 3}, 93);
  auto top = small_config();
  auto least = small_config();
  least.selection = guard::SelectionMode::kLeast;
  auto wide = small_config();
  wide.rho_vis = wide.rho_lang = 0.5;
  guard::GuardProbe p_top(top), p_least(least), p_wide(wide);
  for (auto* p : {&p_top, &p_least, &p_wide}) p->reset(4);
  auto pass = guard::saliency_pass(head, cache, noise, top.n_flow_steps, top.grad_steps(), nullptr);
  auto s_top = p_top.observe(head, cache, pass);
  auto s_least = p_least.observe(head, cache, pass);
  auto s_wide = p_wide.observe(head, cache, pass);
  EXPECT_EQ(s_wide.selection.visual.size(), 6u);
  // top picks the most salient, least the least salient visual position
  const auto g = pass.saliency;
  EXPECT_GE(g[s_top.selection.visual[0]].item<float>(), g[s_least.selection.visual[0]].item<float>());
  // and a probe's step() equals observe() on the same pass
  guard::GuardProbe p_again(top);
  p_again.reset(4);
  EXPECT_EQ(p_again.step(head, cache, noise).features(), s_top.features());
}

// observe_all (one batch of 1 + 3P rows) gives each probe's observe() over a
// whole episode, random selection and calibration included; a probe with
// other probe noise is observed on its own.
TEST(GuardProbe, ObserveAllEqualsEachObserve) {
  guard::AnalyticHead head({4, 3, 2, 5}, 95);
  auto top = small_config();
  auto random = small_config();
  random.selection = guard::SelectionMode::kRandom;
  auto wide = small_config();
  wide.rho_vis = wide.rho_lang = 0.5;
  auto other_noise = small_config();
  other_noise.seed = 99;
  std::vector<guard::ProbeConfig> cfgs{top, random, wide, other_noise};
  std::vector<std::unique_ptr<guard::GuardProbe>> one, all;
  for (const auto& c : cfgs) {
    one.push_back(std::make_unique<guard::GuardProbe>(c));
    all.push_back(std::make_unique<guard::GuardProbe>(c));
    one.back()->reset(6);
    all.back()->reset(6);
  }
  std::vector<guard::GuardProbe*> ptrs;
  for (auto& p : all) ptrs.push_back(p.get());
  for (int t = 0; t < 7; ++t) {
    auto cache = guard::testing::random_cache({}, 300 + t);
    auto noise = guard::gaussian_noise({1, 4, 3}, 400 + t);
    auto pass = guard::saliency_pass(head, cache, noise, top.n_flow_steps, top.grad_steps(), nullptr);
    const auto batched = guard::GuardProbe::observe_all(ptrs, head, cache, pass);
    ASSERT_EQ(batched.size(), cfgs.size());
    for (std::size_t p = 0; p < cfgs.size(); ++p) {
      const auto s = one[p]->observe(head, cache, pass);
      EXPECT_EQ(batched[p].selection.visual, s.selection.visual) << "probe " << p << " step " << t;
      EXPECT_EQ(batched[p].selection.language, s.selection.language);
      const auto a = batched[p].features(), b = s.features();
      for (int k = 0; k < 7; ++k) EXPECT_NEAR(a[k], b[k], 1e-5 * (1 + std::abs(b[k]))) << "probe " << p << " feature " << k;
      EXPECT_NEAR(batched[p].diff_both, s.diff_both, 1e-6 * (1 + s.diff_both));
    }
  }
  // An empty list is an empty result; a NaN cache fails every probe.
  EXPECT_TRUE(guard::GuardProbe::observe_all({}, head, guard::testing::random_cache({}, 1), {}).empty());
  auto bad = guard::testing::random_cache({}, 500);
  bad.keys[0][0][0][0][0] = std::nan("");
  auto pass = guard::saliency_pass(head, guard::testing::random_cache({}, 501), guard::gaussian_noise({1, 4, 3}, 502),
                                   top.n_flow_steps, top.grad_steps(), nullptr);
  for (const auto& s : guard::GuardProbe::observe_all(ptrs, head, bad, pass)) EXPECT_FALSE(s.ok);
  EXPECT_EQ(all[2]->warnings().nonfinite_cache, 1);
}

TEST(GuardProbe, NanCacheIsCountedNotFatal) {
  guard::AnalyticHead head({4, 3, 2, 5}, 101);
  guard::GuardProbe probe(small_config());
  probe.reset(1);
  auto cache = guard::testing::random_cache({}, 102);
  cache.values[1][0][0][3][1] = std::nan("");
  auto s = probe.step(head, cache, guard::gaussian_noise({1, 4, 3}, 103));
  EXPECT_FALSE(s.ok);
  EXPECT_TRUE(std::isnan(s.S));
  EXPECT_EQ(s.b, 0);
  EXPECT_EQ(s.c, 1);
  EXPECT_EQ(probe.warnings().nonfinite_cache, 1);
  EXPECT_NE(s.error.find("non-finite"), std::string::npos);
  // The explicit validation reports it as an error naming the tensor.
  try {
    cache.validate();
    FAIL();
  } catch (const std::invalid_argument& e) {
    EXPECT_NE(std::string(e.what()).find("values[1] contains 1 non-finite"), std::string::npos) << e.what();
  }
  // The episode goes on.
  auto next = probe.step(head, guard::testing::random_cache({}, 104), guard::gaussian_noise({1, 4, 3}, 105));
  EXPECT_TRUE(next.ok);
  EXPECT_EQ(next.t, 1);
}

TEST(GuardProbe, ZeroResponseGivesFiniteSensitivityAndAWarning) {
  ZeroHead head;
  guard::GuardProbe probe(small_config());
  probe.reset(1);
  auto s = probe.step(head, guard::testing::random_cache({}, 111), guard::gaussian_noise({1, 4, 3}, 112));
  ASSERT_TRUE(s.ok);
  EXPECT_EQ(s.S, 0.0);
  EXPECT_TRUE(std::isfinite(s.B));
  EXPECT_NEAR(s.E, std::log(21.0), 1e-6);
  EXPECT_EQ(probe.warnings().zero_response_norm, 1);
}

TEST(GuardProbe, BadInputIsAClearError) {
  guard::AnalyticHead head({4, 3, 2, 5}, 121);
  guard::GuardProbe probe(small_config());
  guard::testing::CacheLayout no_vis;
  no_vis.n_visual = 0;
  auto noise = guard::gaussian_noise({1, 4, 3}, 1);
  EXPECT_THROW(probe.step(head, guard::testing::random_cache(no_vis, 1), noise), std::invalid_argument);
  auto bad = guard::testing::random_cache({}, 2);
  bad.kinds.pop_back();
  EXPECT_THROW(probe.step(head, bad, noise), std::invalid_argument);
  auto cfg = small_config();
  cfg.rho_vis = 2.0;
  EXPECT_THROW(guard::GuardProbe{cfg}, std::invalid_argument);
}
