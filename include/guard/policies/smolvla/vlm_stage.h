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
//   L = w_xy L_xy + L_drawer + L_colour + L_held + L_kind   (w_xy = VlmStageConfig::xy_weight, 1 by default)
// With VlmStageConfig::offset_weight = w_off > 0 the head has kVlmOffsetOutputs more outputs and
// the stage also asks where the target and the place are from the gripper:
//   L_off    = mean over B and 4 columns of (out[20:24] - [target - tcp, place - tcp] (x, y))^2
//   L += w_off L_off
// (tcp = the frame's state x, y / kGroundingScale; entries whose place is NaN are left out). The
// absolute positions need the whole agentview to be read to a few centimetres; the offsets are
// what a grasp needs, and near the object the wrist camera shows them directly.
// The head is dropped afterwards; the action stage starts from the prefix it trained.
//
// The colour swap (VlmStageConfig::colour_swap = p): in a demonstration most frames show the
// gripper at or holding the named cube, so the target position can be read off the gripper in
// the images without the words (the language positions do not see the state token); only the
// first frames need the colour word. With
// probability p a batch group's instruction has its colour words renamed by a uniform
// permutation of the four colours (permute_colour_words) and its rows follow
// (swap_grounding_row): the target becomes the renamed cube, from the rows' cube columns. The
// question then has the statistics of "where is the <colour> cube" on a scene that does not
// depend on it. Never renamed: instructions of tasks that move two named cubes (their current
// sub-goal would not follow the renaming), and a renaming that would produce a held-out
// task's wording (it stays as recorded).
#pragma once

#include <ATen/core/Tensor.h>
#include <array>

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
// Extra outputs with an offset weight > 0: target - tcp and place - tcp (x, y), / kGroundingScale.
inline constexpr std::int64_t kVlmOffsetOutputs = 4;

// VlmStageConfig (its hyper-parameters) is in train.h, beside TrainConfig.

// The loss of one batch and its parts.
struct GroundingLoss {
  at::Tensor total, xy, drawer, colour, held, kind;  // scalars; total carries the graph
  at::Tensor offset;                                 // L_off (0 when offset_weight is 0)
};
// The objective above for head outputs `out` (B, kVlmHeadOutputs) and grounding rows
// `targets` (B, 8) in the layout of sim/grounding.h.
// Rows may have more columns (the cube columns); the first 8 are read. A place entry that is
// NaN (a renamed row that cannot say it) is left out of L_xy's mean.
// offset_weight > 0: `out` has kVlmHeadOutputs + kVlmOffsetOutputs columns and `offsets` (B, 4)
// holds [target - tcp, place - tcp] (x, y); NaN entries are left out of L_off's mean.
GroundingLoss grounding_loss(const at::Tensor& out, const at::Tensor& targets, double xy_weight = 1.0,
                             const at::Tensor& offsets = {}, double offset_weight = 0.0);
// The offsets row of a grounding row and its frame's state: [target - tcp, place - tcp] (x, y)
// in grounding units (the state's first two entries are the tcp's x, y in metres).
std::array<float, 4> grounding_offsets(const float* row, const float* state);

// `text` with every whole word "red", "green", "blue", "yellow" (colour c) replaced by the
// colour word of to[c]; everything else byte for byte.
std::string permute_colour_words(const std::string& text, const std::array<int, 4>& to);
// A grounding row (sim/grounding.h layout, with the cube columns) renamed by `to`: the named
// cube c becomes to[c] (target position from the cube columns, colour, held only when c is
// unchanged), a stacking base renamed likewise (NaN place when no cube stands there); a row
// that names no cube is left as it is.
void swap_grounding_row(float* row, const std::array<int, 4>& to);

// One step's record (the parts as numbers, and two readable scores of the batch).
struct VlmStageStep {
  std::int64_t step = 0;  // 1-based count after the step
  double loss = 0, xy = 0, drawer = 0, colour = 0, held = 0, kind = 0, lr = 0, grad_norm = 0;
  double colour_accuracy = 0;  // of the rows that name a colour (before the update)
  double target_error_m = 0;   // RMS distance of the predicted target position (metres, before the update)
  double offset = 0;           // L_off (offset_weight > 0)
  double offset_error_m = 0;   // RMS distance of the predicted target - tcp offset (metres, offset_weight > 0)
};

// What one step's batch asks: per row, the instruction the prefix reads (renamed or as
// recorded) and the grounding row it must answer (B, 8), after any colour swap.
struct VlmStageBatch {
  std::vector<std::string> instructions;
  at::Tensor targets;
  at::Tensor offsets;  // (B, 4): grounding_offsets of each row and its frame's state
  std::vector<std::pair<std::size_t, std::int64_t>> samples;  // each row's (demo index, frame)
};

// The head on the first frame of every demo whose first row names a cube, with its recorded
// instruction: nothing has moved yet, so the gripper and the state say nothing about which
// cube is meant and only the words can (mid-episode frames show the gripper at the cube).
struct VlmStageFirstFrames {
  std::int64_t frames = 0;
  double target_error_m = 0;    // mean distance of the predicted target position (metres)
  double centroid_error_m = 0;  // the same for the centroid of the four cubes (knows the scene, not the word); NaN without cube columns
  double colour_accuracy = 0;   // of the named colour
};

// Whether the stage's head found the named cube on the first frames: its target error is at
// most kFirstFramesLocalisedRatio of the centroid's (the answer that knows the scene but not the
// word). Measured on tabletop-goal (docs/policies.md): the stages behind grounded policies ended
// at 0.26 and 0.31 of the centroid's error; one with another seed at 0.99 and a 4000-step one at
// 0.87, and neither of their policies read the colour word. False without cube columns (NaN
// centroid) or frames.
inline constexpr double kFirstFramesLocalisedRatio = 0.5;
bool first_frames_localise(const VlmStageFirstFrames& ff);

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
  // The instructions and targets of step `s`'s batch (what step() and evaluate() use).
  VlmStageBatch batch(std::int64_t s);
  // The first-frame check above, `batch` frames per forward.
  VlmStageFirstFrames first_frames(std::int64_t batch = 32);
  // The batch loss step `s` would see, without updating.
  VlmStageStep evaluate(std::int64_t s);
  // Steps done so far.
  std::int64_t steps_done() const;
  // The head's parameters ("head.weight" (20, E), "head.bias" (20); 24 rows with an offset weight).
  std::vector<std::pair<std::string, at::Tensor>> head_parameters() const;

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

}  // namespace smolvla
}  // namespace guard
