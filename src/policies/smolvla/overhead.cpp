#include "guard/policies/smolvla/overhead.h"

#include <torch/torch.h>

#include <algorithm>
#include <chrono>
#include <vector>

#include "guard/core/flow_sampler.h"
#include "guard/core/timing.h"
#include "guard/probe/guard_probe.h"

namespace guard {
namespace smolvla {

namespace {

using guard::median_ms;

}  // namespace

PrefixInputs random_prefix_inputs(const SmolVLAConfig& c, std::int64_t n_language, std::uint64_t seed) {
  PrefixInputs in;
  const auto S = c.prefix.vision.image_size;
  in.images = torch::tanh(gaussian_noise({1, c.prefix.n_cameras, 3, S, S}, seed));
  const auto L = c.tokenizer_max_length;
  const auto n = std::min<std::int64_t>(n_language, L);
  auto gen = at::detail::createCPUGenerator(seed + 1);
  in.tokens = torch::zeros({1, L}, torch::kLong);
  in.tokens.narrow(1, 0, n).copy_(torch::randint(c.prefix.text.vocab_size, {1, n}, gen, torch::kLong));
  in.token_mask = torch::zeros({1, L}, torch::kBool);
  in.token_mask.narrow(1, 0, n).fill_(true);
  in.state = gaussian_noise({1, c.prefix.max_state_dim}, seed + 2);
  return in;
}

OverheadTiming time_action_generation(SmolVLA& policy, const PrefixInputs& inputs, ProbeConfig probe, int reps,
                                      std::uint64_t seed) {
  const auto& c = policy.config();
  probe.n_flow_steps = static_cast<int>(c.num_steps);
  probe.validate();
  OverheadTiming out;
  out.reps = reps;
  const auto noise = gaussian_noise({1, c.expert.chunk_size, c.expert.max_action_dim}, seed);
  at::Tensor plain_chunk, guard_chunk;
  {
    torch::NoGradGuard no_grad;
    out.prefix_ms = median_ms(reps, [&] { policy.encode(inputs); });
    out.plain_ms = median_ms(reps, [&] {
      auto cache = policy.encode(inputs).cache;
      plain_chunk = policy.sample(cache, noise);
    });
  }
  GuardProbe guard_probe(probe);
  guard_probe.reset(seed);
  out.guard_ms = median_ms(reps, [&] {
    KVCache cache;
    {
      torch::NoGradGuard no_grad;  // the prefix is not differentiated: saliency is w.r.t. the cache
      cache = policy.encode(inputs).cache;
    }
    SaliencyPass pass;
    guard_probe.step(policy.expert(), cache, noise, &pass);
    guard_chunk = pass.actions;
  });
  out.ratio = out.guard_ms / out.plain_ms;
  out.chunk_max_abs_diff = (guard_chunk - plain_chunk).abs().max().item<double>();
  // FLOPs for the layout actually run: padding positions are computed too, so
  // the language length is the padded one.
  out.flops = smolvla_flops(c, inputs.tokens.size(1), probe.saliency_steps, 4);
  out.flop_ratio = out.flops.ratio();
  return out;
}

nlohmann::json flops_to_json(const FlopCount& f) {
  return {{"vision_gflops", f.vision / 1e9},          {"prefix_gflops", f.prefix / 1e9},
          {"expert_step_gflops", f.expert_step / 1e9}, {"n_steps", f.n_steps},
          {"saliency_backward_gflops", f.saliency_backward / 1e9}, {"probe_gflops", f.probe / 1e9},
          {"generation_tflops", f.generation() / 1e12}, {"with_guard_tflops", f.with_guard() / 1e12},
          {"flop_ratio", f.ratio()},                   {"prefix_positions", f.prefix_positions}};
}

nlohmann::json timing_to_json(const OverheadTiming& t, int saliency_steps) {
  return {{"saliency_steps", saliency_steps == 0 ? nlohmann::json("all") : nlohmann::json(saliency_steps)},
          {"prefix_ms", t.prefix_ms},
          {"plain_ms", t.plain_ms},
          {"guard_ms", t.guard_ms},
          {"ratio", t.ratio},
          {"flop_ratio", t.flop_ratio},
          {"flops", flops_to_json(t.flops)},
          {"chunk_max_abs_diff", t.chunk_max_abs_diff},
          {"reps", t.reps}};
}

nlohmann::json time_saliency_settings(SmolVLA& policy, const PrefixInputs& inputs, int reps, std::uint64_t seed) {
  nlohmann::json runs = nlohmann::json::array();
  for (int s : {0, 1}) {
    ProbeConfig pc;
    pc.saliency_steps = s;
    runs.push_back(timing_to_json(time_action_generation(policy, inputs, pc, reps, seed), s));
  }
  return runs;
}

}  // namespace smolvla
}  // namespace guard
