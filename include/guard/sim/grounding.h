// Grounding labels of one frame: what a vision-language model should be able
// to read off the images and the instruction of a tabletop episode, computed
// from the simulator state. They are the targets of the VLM stage that runs
// before action training (policies/smolvla/vlm_stage.h), as SmolVLA starts
// from a pretrained SmolVLM: which object the instruction names, where it is,
// where it must go, whether it is held, how far the drawer is open.
//
// The "current" sub-goal is the first one that does not hold yet (the last
// one once all hold), so a two-step task names its second object after the
// first is placed.
#pragma once

#include <array>

#include "guard/sim/tasks.h"
#include "guard/sim/world_state.h"

namespace guard::sim {

// Columns of a grounding row (float32), in this order. Files written before the cube
// columns existed have the first 8 (kGroundCubesX) only.
enum GroundingColumn : int {
  kGroundTargetX = 0,  // x of the current sub-goal's object (its drawer handle or button for a state sub-goal), / kGroundingScale
  kGroundTargetY,      // its y, / kGroundingScale
  kGroundPlaceX,       // x of where it must go (plate, bowl, basket, target, bottom cube, drawer tray, handle, button), / kGroundingScale
  kGroundPlaceY,       // its y, / kGroundingScale
  kGroundDrawer,       // drawer opening / 0.13 (0 without a cabinet)
  kGroundColour,       // colour of the current object: 0 red, 1 green, 2 blue, 3 yellow, -1 none (a state sub-goal)
  kGroundHeld,         // 1 when the current object is held by both fingers, else 0
  kGroundKind,         // the current sub-goal's Subgoal::Kind as a number (0..kNumSubgoalKinds-1)
  kGroundCubesX,       // x, y of every named cube, in colour order (red, green, blue, yellow), / kGroundingScale:
                       // columns kGroundCubesX + 2 c (x) and + 2 c + 1 (y) of colour c; so a VLM stage can ask
                       // where any colour is, not only the one the instruction names (0, 0 for a parked cube)
  kGroundingDims = kGroundCubesX + 8,
};
// Metres per unit of the position columns (the table's half width).
inline constexpr double kGroundingScale = 0.3;
// Number of named cube colours (the first Object values).
inline constexpr int kNumNamedCubes = 4;
// Columns of the labels about the current sub-goal (the rows of files written before the cube columns).
inline constexpr int kGroundingSubgoalDims = kGroundCubesX;
// Number of Subgoal::Kind values.
inline constexpr int kNumSubgoalKinds = 10;

// The grounding row of the state ws of an episode of task.
std::array<float, kGroundingDims> grounding_labels(const TaskSpec& task, const WorldState& ws);

}  // namespace guard::sim
