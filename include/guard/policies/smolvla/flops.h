// Analytic FLOP counts of one action generation (2 FLOPs per multiply-add;
// matrix products and attention only: norms, activations, softmax and RoPE are
// O(N*E) and left out, as in the paper's count). Per stage: vision tower +
// connector, VLM prefix, one expert step, and GUARD's extra work (saliency
// backward through the expert, the batched counterfactual probe step).
#pragma once

#include <cstdint>
#include <string>

#include "guard/policies/smolvla/policy.h"

namespace guard {
namespace smolvla {

// FLOPs of each stage of one action generation and of GUARD on top of it.
struct FlopCount {
  double vision = 0;          // all cameras: patch embedding, ViT blocks, connector / projector
  double prefix = 0;          // VLM text layers over the prefix
  double expert_step = 0;     // one velocity evaluation (suffix embedding, expert layers, output)
  std::int64_t n_steps = 10;  // K
  double saliency_backward = 0;  // backward of Phi(A) to the cache through grad_steps expert steps (frozen weights)
  double probe = 0;           // one batched counterfactual velocity call (probe_batch x expert_step)
  std::int64_t prefix_positions = 0;  // N

  // vision + prefix + K * expert_step.
  double generation() const { return vision + prefix + static_cast<double>(n_steps) * expert_step; }
  // generation() + saliency_backward + probe.
  double with_guard() const { return generation() + saliency_backward + probe; }
  // with_guard() / generation().
  double ratio() const { return with_guard() / generation(); }
};

// The count for a SmolVLA config with every camera present and n_language
// language tokens; the saliency backward covers grad_steps expert steps
// (0: all K) and the probe evaluates probe_batch counterfactual copies.
FlopCount smolvla_flops(const SmolVLAConfig& config, std::int64_t n_language = 48, std::int64_t grad_steps = 0,
                        std::int64_t probe_batch = 4);

// The same count for Pi0's shapes (PaliGemma: SigLIP So400m/14 at 224 with
// 3 cameras, Gemma 2B prefix of 816 positions, Gemma-300M expert over 51
// suffix tokens with joint prefix+suffix attention); the paper's cross-check.
FlopCount pi0_flops(std::int64_t n_cameras = 3, std::int64_t n_language = 48, std::int64_t grad_steps = 0,
                    std::int64_t probe_batch = 4);

// One line per stage in GFLOPs, for reports.
std::string describe(const FlopCount& count);

}  // namespace smolvla
}  // namespace guard
