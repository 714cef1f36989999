// The VLM stage: supervised vision-language pretraining of the prefix (vision
// tower, connector, embeddings and text layers) before action training, as
// SmolVLA starts from a pretrained SmolVLM rather than from random weights.
//
// Data: demonstration frames with their grounding rows (obs/grounding, the
// simulator's labels of sim/grounding.h). Objective, from the mean f (B, F) over
// the real language positions (so every answer must pass through the words, and
// the words attend to the images) of what VlmStageConfig::head_input names: the
// last layer's cached values (F = H_kv x D, default: what the action expert's last
// layer attends to) or the final hidden states (F = E):
//   out = W f + b                      (B, kVlmHeadOutputs)
//   L_xy     = mean over B and 4 columns of (out[0:4] - [target x, y, place x, y])^2
//   L_drawer = mean over B of (out[4] - drawer)^2
//   L_colour = cross-entropy of out[5:9] against the named colour, over rows that name one (0 when none do)
//   L_held   = binary cross-entropy of out[9] against held
//   L_kind   = cross-entropy of out[10:20] against the sub-goal kind
//   L = L_xy + L_drawer + L_colour + L_held + L_kind
// The head is dropped afterwards; the action stage starts from the prefix it trained.
#pragma once

#include <ATen/core/Tensor.h>

#include <cstdint>
#include <memory>
#include <string>
#include <utility>
#include <vector>

#include "guard/policies/smolvla/policy.h"
#include "guard/policies/smolvla/tokenizer.h"
#include "guard/policies/smolvla/train.h"

namespace guard {
namespace smolvla {

// Outputs of the stage's head: 4 positions, drawer, 4 colour logits, held logit, 10 kind logits.
inline constexpr std::int64_t kVlmHeadOutputs = 20;

// VlmStageConfig (its hyper-parameters) is in train.h, beside TrainConfig.

// The loss of one batch and its parts.
struct GroundingLoss {
  at::Tensor total, xy, drawer, colour, held, kind;  // scalars; total carries the graph
};
// The objective above for head outputs `out` (B, kVlmHeadOutputs) and grounding rows
// `targets` (B, 8) in the layout of sim/grounding.h.
GroundingLoss grounding_loss(const at::Tensor& out, const at::Tensor& targets);

// One step's record (the parts as numbers, and two readable scores of the batch).
struct VlmStageStep {
  std::int64_t step = 0;  // 1-based count after the step
  double loss = 0, xy = 0, drawer = 0, colour = 0, held = 0, kind = 0, lr = 0, grad_norm = 0;
  double colour_accuracy = 0;  // of the rows that name a colour (before the update)
  double target_error_m = 0;   // RMS distance of the predicted target position (metres, before the update)
};

// The stage: fixed policy, demos and config; per-run state = step count, head, AdamW moments.
class VlmStage {
 public:
  // Throws when the config is invalid or a demo has no grounding rows. The policy's prefix
  // is made trainable; the action expert's parameters are left alone.
  VlmStage(SmolVLA& policy, const Tokenizer& tokenizer, const std::vector<Demo>& demos, const VlmStageConfig& config);
  ~VlmStage();
  VlmStage(const VlmStage&) = delete;
  VlmStage& operator=(const VlmStage&) = delete;

  // One optimisation step (deterministic given seed and step count).
  VlmStageStep step();
  // The batch loss step `s` would see, without updating.
  VlmStageStep evaluate(std::int64_t s);
  // Steps done so far.
  std::int64_t steps_done() const;
  // The head's parameters ("head.weight" (20, E), "head.bias" (20)).
  std::vector<std::pair<std::string, at::Tensor>> head_parameters() const;

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

}  // namespace smolvla
}  // namespace guard
