// The tabletop task registry: ten language-conditioned tasks with their
// instructions, initial-state distributions, variation knobs and success
// predicates evaluated from the simulator state (thresholds documented in
// docs/sim.md and in each TaskSpec::success_rule).
#pragma once

#include <cstdint>
#include <string>
#include <vector>

#include "guard/sim/world_state.h"

namespace guard::sim {

// How much harder than the demonstrations an episode is. Defaults = nominal.
struct VariationConfig {
  double position_range_scale = 1.0;  // multiplies the half-width of every placement range (>= 0; clipped to the table)
  int n_distractors = 0;              // extra objects never named by the instruction, 0..3
  double color_jitter = 0.0;          // max absolute change of each rgb channel of objects, fixtures and table, 0..0.5
  double light_jitter = 0.0;          // max relative change of light intensity and direction, 0..0.9
  double action_noise = 0.0;          // std of Gaussian noise added to every action component before clipping, >= 0
  double ee_start_jitter = 0.02;      // half-width (m) of the uniform offset of the initial gripper position, 0..0.1
  // Detours (DART-style demonstrations with large, correlated perturbations):
  // per-step probability, 0..1, that a push starts; a push replaces the x/y
  // components of the next kPushSteps executed actions with one random
  // direction of magnitude 0.4-1 (action units, so 2.4-6 cm in all), the
  // gripper and z components are kept. The policy being recorded is not told.
  double action_push = 0.0;
  static constexpr int kPushSteps = 4;

  // The demonstration setting (all defaults).
  static VariationConfig nominal();
  // The default evaluation setting of guard rollout / eval-policy / demo: 1.25x
  // position ranges, 1 distractor, action noise 0.1 (start jitter as nominal).
  // Chosen by measurement, between nominal() and harder(), so that the shipped
  // policy fails naturally without failing almost everywhere (docs/sim.md).
  static VariationConfig evaluation();
  // The wide setting: 1.5x position ranges, 2 distractors, colour jitter 0.12,
  // light jitter 0.35, action noise 0.1, start jitter 0.04.
  static VariationConfig harder();
  // Lists every out-of-range field with the accepted range; empty when valid.
  std::vector<std::string> problems() const;
  // Throws SimError naming every problem.
  void validate() const;
  // Serialises as a JSON object (field names as above).
  std::string to_json() const;
  // Parses to_json() output; unknown or ill-typed fields throw SimError naming them.
  static VariationConfig from_json(const std::string& json);
  // Field-wise equality.
  bool operator==(const VariationConfig& o) const;
};

// A uniform range [lo, hi].
struct Range {
  double lo = 0, hi = 0;
};

// Where one item (object or fixture) starts: uniform in x, y and yaw.
struct Placement {
  bool is_fixture = false;
  int item = 0;     // Object or Fixture value
  Range x, y;       // nominal range of the body origin (m)
  Range yaw;        // rotation about z (rad)
};

// Sampled initial state of an episode.
struct InitialState {
  std::array<bool, kNumObjects> object_active{};
  std::array<Vec3, kNumObjects> object_pos{};   // centre (z = resting height)
  std::array<double, kNumObjects> object_yaw{};
  std::array<bool, kNumFixtures> fixture_active{};
  std::array<Vec3, kNumFixtures> fixture_pos{};
  double drawer_opening = 0;  // m
  Vec3 tcp_start{};           // initial tool centre point
};

// One task of the suite.
struct TaskSpec {
  std::string id;              // e.g. "pick_place_bowl"
  std::string instruction;     // LIBERO-style, e.g. "put the red cube in the bowl"
  std::string skill;           // "pick_place", "push", "open_drawer", "close_drawer", "press_button", "stack" or "two_step"
  int n_subgoals = 1;          // 2 for the two-step tasks
  int max_steps = 200;         // control steps at 20 Hz before the episode times out
  std::vector<Placement> placements;  // items on the table (distractors are added by VariationConfig)
  Range drawer_opening;        // initial drawer opening (m)
  std::string success_rule;    // the predicate and its thresholds, in words

  // One flag per sub-goal, evaluated from the state.
  std::vector<bool> subgoals(const WorldState& ws) const;
  // True when every sub-goal holds.
  bool success(const WorldState& ws) const;
};

// The ten tasks, in a fixed order (index = task index in demonstration files).
const std::vector<TaskSpec>& tabletop_tasks();
// Ids of the ten tasks in registry order.
std::vector<std::string> task_ids();
// The task with that id; throws SimError listing the known ids when unknown.
const TaskSpec& find_task(const std::string& id);
// Index of a task id in tabletop_tasks(); throws like find_task.
int task_index(const std::string& id);
// Resolves "all" or a comma-separated id list; throws on an unknown or repeated id.
std::vector<std::string> resolve_task_list(const std::string& list);

// Samples an initial state (objects, fixtures, distractors, drawer, gripper)
// from the task's ranges widened by the variation, rejecting overlaps.
// Deterministic in seed. Throws SimError when no overlap-free layout is found.
InitialState sample_initial_state(const TaskSpec& task, const VariationConfig& variation, std::uint64_t seed);

// Success thresholds shared by the predicates (metres unless noted).
namespace thresholds {
inline constexpr double kPlateRadius = 0.055;     // object centre within this xy distance of a plate centre
inline constexpr double kPlateMaxHeight = 0.045;  // and its centre below this height above the table
inline constexpr double kBowlRadius = 0.05;       // object centre within this xy distance of the bowl centre
inline constexpr double kBowlMaxHeight = 0.05;
inline constexpr double kBasketHalf = 0.07;       // object centre within this |dx|, |dy| of the basket centre
inline constexpr double kBasketMaxHeight = 0.06;
inline constexpr double kPushRadius = 0.03;       // cube centre within this xy distance of the target centre
inline constexpr double kStackXY = 0.02;          // top cube centre within this xy distance of the bottom cube centre
inline constexpr double kStackDzLo = 0.03, kStackDzHi = 0.05;  // and this far above it
inline constexpr double kDrawerOpen = 0.10;       // drawer opening at least this
inline constexpr double kDrawerClosed = 0.01;     // drawer opening at most this
inline constexpr double kDrawerOpenForCube = 0.08;  // drawer open at least this with the cube inside its tray
inline constexpr double kButtonPressed = 0.008;   // button cap pressed at least this deep
}  // namespace thresholds

}  // namespace guard::sim
