// Wall-clock cost of full Pi0 action generation (vision + Gemma prefix + K
// expert steps with the state in the suffix) with and without GUARD, measured
// side by side in one process next to the analytic FLOP ratio. For
// `guard bench overhead --policy pi0-shaped` (random weights).
#pragma once

#include <cstdint>
#include <nlohmann/json.hpp>

#include "guard/policies/pi0/policy.h"
#include "guard/policies/smolvla/overhead.h"  // OverheadTiming, timing_to_json
#include "guard/probe/config.h"

namespace guard {
namespace pi0 {

using smolvla::OverheadTiming;

// Random inputs (batch 1): every camera present, n_language real tokens
// right-padded to tokenizer_max_length, images in [-1, 1].
Pi0Inputs random_pi0_inputs(const Pi0Config& config, std::int64_t n_language, std::uint64_t seed);

// Times plain and GUARD action generation (GuardProbe::step on Pi0Head) `reps`
// times each after a warm-up pair, alternating plain and GUARD (medians; the
// prefix time is the plain runs' encode part); `probe.n_flow_steps` is set to num_steps.
OverheadTiming time_pi0_generation(Pi0& policy, const Pi0Inputs& inputs, ProbeConfig probe, int reps, std::uint64_t seed);

// Bytes a Pi0 of this config needs to run GUARD on it (float32 weights and
// their initialisation temporaries, activations of the prefix and of the saliency
// chain), an estimate for refusing runs that cannot fit in memory.
std::int64_t pi0_memory_estimate(const Pi0Config& config);

}  // namespace pi0
}  // namespace guard
