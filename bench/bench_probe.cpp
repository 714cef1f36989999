// Micro-benchmarks of the probe's stages on a small SmolVLA-architecture
// expert (4 layers, width 96, chunk 10, cache 80 positions). The ratio
// benchmark at real dimensions is `guard bench overhead`.
#include <benchmark/benchmark.h>
#include <torch/torch.h>

#include "guard/core/flow_sampler.h"
#include "guard/policies/smolvla/expert.h"
#include "guard/probe/ablation.h"
#include "guard/probe/counterfactual_probe.h"
#include "guard/probe/guard_probe.h"

namespace {

struct Fixture {
  guard::smolvla::ExpertConfig cfg;
  std::unique_ptr<guard::smolvla::ActionExpert> expert;
  guard::KVCache cache;
  at::Tensor noise;

  Fixture() {
    cfg.n_layers = 4;
    cfg.width = 96;
    cfg.n_heads = 6;
    cfg.n_kv_heads = 2;
    cfg.head_dim = 16;
    cfg.mlp_dim = 256;
    cfg.chunk_size = 10;
    expert = std::make_unique<guard::smolvla::ActionExpert>(cfg, 1);
    auto gen = at::detail::createCPUGenerator(2);
    for (int i = 0; i < 64; ++i) cache.kinds.push_back(guard::TokenKind::kVisual);
    for (int i = 0; i < 15; ++i) cache.kinds.push_back(guard::TokenKind::kLanguage);
    cache.kinds.push_back(guard::TokenKind::kOther);
    for (int l = 0; l < cfg.n_layers; ++l) {
      cache.keys.push_back(torch::randn({1, cfg.n_kv_heads, 80, cfg.head_dim}, gen));
      cache.values.push_back(torch::randn({1, cfg.n_kv_heads, 80, cfg.head_dim}, gen));
    }
    noise = guard::gaussian_noise({1, cfg.chunk_size, cfg.max_action_dim}, 3);
  }
};

Fixture& fixture() {
  static Fixture f;
  return f;
}

void BM_PlainSampling(benchmark::State& st) {
  auto& f = fixture();
  torch::NoGradGuard ng;
  for (auto _ : st) benchmark::DoNotOptimize(guard::sample_flow(*f.expert, f.cache, f.noise, 10, 0));
}
BENCHMARK(BM_PlainSampling)->Unit(benchmark::kMillisecond);

void BM_SaliencyPass(benchmark::State& st) {
  auto& f = fixture();
  const int grad_steps = static_cast<int>(st.range(0));
  for (auto _ : st)
    benchmark::DoNotOptimize(guard::saliency_pass(*f.expert, f.cache, f.noise, 10, grad_steps, nullptr));
}
BENCHMARK(BM_SaliencyPass)->Arg(10)->Arg(1)->Unit(benchmark::kMillisecond);

void BM_CounterfactualBatch(benchmark::State& st) {
  auto& f = fixture();
  guard::Selection sel{{0, 5, 9, 11, 40, 41, 63}, {64, 70}};
  for (auto _ : st) benchmark::DoNotOptimize(guard::counterfactual_batch(f.cache, sel));
}
BENCHMARK(BM_CounterfactualBatch)->Unit(benchmark::kMicrosecond);

void BM_BatchedProbe(benchmark::State& st) {
  auto& f = fixture();
  auto b4 = guard::counterfactual_batch(f.cache, {{0, 5}, {64}});
  auto A = guard::sample_flow(*f.expert, f.cache, f.noise, 10);
  for (auto _ : st) benchmark::DoNotOptimize(guard::counterfactual_probe(*f.expert, b4, A, f.noise, 0.05));
}
BENCHMARK(BM_BatchedProbe)->Unit(benchmark::kMillisecond);

void BM_GuardStep(benchmark::State& st) {
  auto& f = fixture();
  guard::ProbeConfig cfg;
  guard::GuardProbe probe(cfg);
  probe.reset(0);
  for (auto _ : st) benchmark::DoNotOptimize(probe.step(*f.expert, f.cache, f.noise));
}
BENCHMARK(BM_GuardStep)->Unit(benchmark::kMillisecond);

}  // namespace

BENCHMARK_MAIN();
