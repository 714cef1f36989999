#include "guard/policies/pi0/overhead.h"

#include <ATen/CPUGeneratorImpl.h>
#include <torch/torch.h>

#include <algorithm>
#include <chrono>
#include <vector>

#include "guard/core/flow_sampler.h"
#include "guard/policies/pi0/flops.h"
#include "guard/probe/guard_probe.h"

namespace guard {
namespace pi0 {

Pi0Inputs random_pi0_inputs(const Pi0Config& c, std::int64_t n_language, std::uint64_t seed) {
  Pi0Inputs in;
  const auto S = c.vision.image_size;
  in.images = torch::tanh(gaussian_noise({1, c.n_cameras, 3, S, S}, seed));
  const auto L = c.tokenizer_max_length;
  const auto n = std::min<std::int64_t>(n_language, L);
  auto gen = at::detail::createCPUGenerator(seed + 1);
  in.tokens = torch::zeros({1, L}, torch::kLong);
  in.tokens.narrow(1, 0, n).copy_(torch::randint(c.vocab_size, {1, n}, gen, torch::kLong));
  in.token_mask = torch::zeros({1, L}, torch::kBool);
  in.token_mask.narrow(1, 0, n).fill_(true);
  return in;
}

OverheadTiming time_pi0_generation(Pi0& policy, const Pi0Inputs& inputs, ProbeConfig probe, int reps, std::uint64_t seed) {
  const auto& c = policy.config();
  probe.n_flow_steps = static_cast<int>(c.num_steps);
  probe.validate();
  OverheadTiming out;
  out.reps = reps;
  const auto noise = gaussian_noise({1, c.chunk_size, c.max_action_dim}, seed);
  const auto state = gaussian_noise({1, c.max_state_dim}, seed + 1);
  GuardProbe guard_probe(probe);
  guard_probe.reset(seed);
  at::Tensor plain_chunk, guard_chunk;
  using clock = std::chrono::steady_clock;
  auto ms = [](clock::time_point a, clock::time_point b) { return std::chrono::duration<double, std::milli>(b - a).count(); };
  // Plain and GUARD alternate (one warm-up pair first), so that load from other
  // processes on a shared machine falls on both alike.
  std::vector<double> prefix, plain, guarded;
  for (int r = 0; r <= reps; ++r) {
    {
      torch::NoGradGuard no_grad;
      const auto a = clock::now();
      auto cache = policy.encode(inputs).cache;
      const auto b = clock::now();
      plain_chunk = policy.sample(cache, state, noise);
      const auto e = clock::now();
      if (r > 0) {
        prefix.push_back(ms(a, b));
        plain.push_back(ms(a, e));
      }
    }
    const auto a = clock::now();
    KVCache cache;
    {
      torch::NoGradGuard no_grad;  // saliency is with respect to the cache, not the prefix weights
      cache = policy.encode(inputs).cache;
    }
    Pi0Head head = policy.head(state);
    SaliencyPass pass;
    guard_probe.step(head, cache, noise, &pass);
    guard_chunk = pass.actions;
    if (r > 0) guarded.push_back(ms(a, clock::now()));
  }
  auto median = [](std::vector<double> v) {
    std::sort(v.begin(), v.end());
    return v.empty() ? 0.0 : v[v.size() / 2];
  };
  out.prefix_ms = median(prefix);
  out.plain_ms = median(plain);
  out.guard_ms = median(guarded);
  out.ratio = out.guard_ms / out.plain_ms;
  out.chunk_max_abs_diff = (guard_chunk - plain_chunk).abs().max().item<double>();
  out.flops = pi0_flops(c, inputs.tokens.size(1), probe.saliency_steps, 4);
  out.flop_ratio = out.flops.ratio();
  return out;
}

std::int64_t pi0_memory_estimate(const Pi0Config& c) {
  const auto params = pi0_parameter_count(c).total();
  // weights + the largest initialisation temporary (the embedding table)
  const std::int64_t weights = 4 * params + 4 * c.vocab_size * c.text.width;
  // prefix activations (one layer's MLP at a time, plus the cache), the vision tower per camera batch
  const std::int64_t N = c.prefix_positions();
  const std::int64_t prefix = 4 * (N * c.text.mlp_dim * 3 + 2 * c.text.n_layers * N * c.text.n_kv_heads * c.text.head_dim);
  const std::int64_t vision = 4 * c.n_cameras * c.vision.n_patches() * (c.vision.mlp_dim * 2 + c.vision.n_patches() * c.vision.n_heads);
  // saliency: every expert step's activations kept for the backward (5 x batch of the probe margin)
  const std::int64_t S = c.chunk_size + 1;
  const std::int64_t step = 4 * c.expert.n_layers * S * (6 * c.expert.mlp_dim + c.expert.n_heads * (N + S) * 2);
  return weights + prefix + vision + 5 * c.num_steps * step;
}

}  // namespace pi0
}  // namespace guard
