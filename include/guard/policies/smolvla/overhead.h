// Wall-clock cost of full SmolVLA action generation (prefix pass + K expert
// steps) with and without GUARD, measured side by side in one process, next to
// the analytic FLOP ratio. For `guard bench overhead --policy smolvla-shaped`.
#pragma once

#include <cstdint>
#include <nlohmann/json.hpp>

#include "guard/policies/smolvla/flops.h"
#include "guard/policies/smolvla/policy.h"
#include "guard/probe/config.h"

namespace guard {
namespace smolvla {

// Median timings (milliseconds) of one action generation.
struct OverheadTiming {
  double prefix_ms = 0;   // the VLM prefix pass alone (vision + text layers)
  double plain_ms = 0;    // prefix + K-step sampling without autograd
  double guard_ms = 0;    // prefix + GuardProbe::step (sampling with saliency backward + batched probe)
  double ratio = 0;       // guard_ms / plain_ms
  double chunk_max_abs_diff = 0;  // |chunk(GUARD) - chunk(plain)|_max: GUARD must not change the actions
  FlopCount flops;        // analytic count for the same shapes and probe settings
  double flop_ratio = 0;  // flops.ratio()
  int reps = 0;           // timed repetitions per variant (after one warm-up)
};

// Random inputs for a config: every camera present, n_language real tokens
// (right-padded to tokenizer_max_length), Gaussian state, images in [-1, 1].
PrefixInputs random_prefix_inputs(const SmolVLAConfig& config, std::int64_t n_language, std::uint64_t seed);

// Times plain and GUARD action generation on `policy` for `inputs` (batch 1),
// `reps` times each after a warm-up, with the probe configured by `probe`
// (its n_flow_steps is set to the policy's num_steps).
OverheadTiming time_action_generation(SmolVLA& policy, const PrefixInputs& inputs, ProbeConfig probe, int reps,
                                      std::uint64_t seed);

// JSON of a FLOP count: {vision_gflops, prefix_gflops, expert_step_gflops, n_steps,
// saliency_backward_gflops, probe_gflops, generation_tflops, with_guard_tflops,
// flop_ratio, prefix_positions}.
nlohmann::json flops_to_json(const FlopCount& f);
// JSON of a timing run: {saliency_steps ("all" or the count), prefix_ms, plain_ms,
// guard_ms, ratio, flop_ratio, flops, chunk_max_abs_diff, reps}.
nlohmann::json timing_to_json(const OverheadTiming& t, int saliency_steps);
// time_action_generation with the default probe and saliency through all steps, then
// through the last step only: a JSON array of the two timing_to_json runs.
nlohmann::json time_saliency_settings(SmolVLA& policy, const PrefixInputs& inputs, int reps, std::uint64_t seed);

}  // namespace smolvla
}  // namespace guard
