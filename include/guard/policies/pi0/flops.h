// Analytic FLOP count of one Pi0 action generation from its config (2 FLOPs
// per multiply-add, matrix products and attention only, as smolvla/flops.h):
// vision (patch embedding, SigLIP blocks, projector) per camera, the Gemma
// prefix over N = C*T + L positions, and per Euler step the suffix embedding,
// the expert's S = H + 1 tokens attending [N prefix ; S suffix] keys in every
// layer, and action_out_proj. At pi0_base(3) (N = 816) this is 4.379 TF.
#pragma once

#include <cstdint>

#include "guard/policies/pi0/config.h"
#include "guard/policies/smolvla/flops.h"  // FlopCount

namespace guard {
namespace pi0 {

using smolvla::FlopCount;

// The count for a config with every camera present and n_language language
// tokens (< 0: tokenizer_max_length); the saliency backward covers grad_steps
// expert steps (0: all K), the probe probe_batch counterfactual copies.
FlopCount pi0_flops(const Pi0Config& config, std::int64_t n_language = -1, std::int64_t grad_steps = 0,
                    std::int64_t probe_batch = 4);

}  // namespace pi0
}  // namespace guard
