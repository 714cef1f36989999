// The token-embedding saliency target of the appendix "Choice of Saliency
// and Ablation Target": gradients go through the action head AND the VLM to
// the embeddings entering it; the most salient embeddings are replaced by
// their modality mean and the modified embeddings are propagated through the
// VLM again to give the counterfactual caches of the same batched probe.
#pragma once

#include <ATen/core/Tensor.h>

#include "guard/probe/counterfactual_probe.h"
#include "guard/probe/saliency.h"
#include "guard/probe/selection.h"
#include "guard/rollout/loop_policy.h"

namespace guard::rollout {

struct EmbeddingProbe {
  at::Tensor saliency;       // (N) ||dPhi/de_i||_2 over the embedding width
  Selection selection;       // per modality, config's rho and mode
  ProbeResponses responses;  // r+, r^-vis, r^-lang, r^-both under the recomputed caches
};

// Runs the embedding-target saliency and probe for one observation: noise
// (1, H, A) is the executed sampling noise and actions (1, H, A) the chunk it
// gave, xi the probe noise; cfg gives rho, mode (top or least), K and lambda_p.
// With `kv_pass` (the KV-cache saliency pass of the same call, through the
// same grad_steps) the embedding gradient is its cache gradient pulled back
// through the VLM (chain rule: one VLM backward instead of re-running the
// flow chain); without it, or when that pass has no gradients, Phi is
// back-propagated through a fresh flow chain. Both give the same saliency up
// to float rounding.
EmbeddingProbe embedding_probe(LoopPolicy& policy, const EncodedObservation& enc, const at::Tensor& noise,
                               const at::Tensor& actions, const at::Tensor& xi, const ProbeConfig& cfg,
                               const SaliencyPass* kv_pass = nullptr);

}  // namespace guard::rollout
