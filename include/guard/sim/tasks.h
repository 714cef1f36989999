// The task registry of the two suites: "tabletop" (ten tasks, each with its own
// objects and one instruction) and "tabletop-goal" (three shared scene families
// in which the instruction alone decides the target object and the goal; 43
// compositions plus reworded ones, some held out). Each task has its
// instructions, initial-state distribution, variation knobs and a success
// predicate evaluated from the simulator state (thresholds documented in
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
  int instruction = 0;        // index into TaskSpec::instructions of this episode's wording
};

// What one sub-goal asks of the state.
struct Subgoal {
  enum class Kind {
    kInBowl,             // object in the bowl
    kOnPlate,            // object on `fixture` (a plate)
    kInBasket,           // object in the basket
    kOnTarget,           // object pushed onto the target disk
    kStackedOn,          // object resting on `base`
    kInDrawer,           // object in the drawer tray, the drawer open >= kDrawerOpenForCube
    kDrawerOpen,         // drawer opening >= kDrawerOpen
    kDrawerOpenForCube,  // drawer opening >= kDrawerOpenForCube
    kDrawerClosed,       // drawer opening <= kDrawerClosed
    kButtonPressed,      // button cap pressed >= kButtonPressed
  };
  Kind kind = Kind::kInBowl;
  Object object = Object::kRedCube;      // the object moved (object kinds)
  Fixture fixture = Fixture::kPlateLeft;  // the plate (kOnPlate)
  Object base = Object::kBlueCube;        // the bottom cube (kStackedOn)
  double place_dx = 0;                    // the expert's release point: x offset from the goal centre (m)

  // True for the kinds that move `object` to a place.
  bool moves_object() const;
  // True when `o` is at this sub-goal's place (the predicate with `o` for `object`).
  bool holds_for(const WorldState& ws, Object o) const;
  // True when the sub-goal holds.
  bool holds(const WorldState& ws) const { return holds_for(ws, object); }
};

// One task of a suite.
struct TaskSpec {
  std::string id;              // e.g. "pick_place_bowl"
  std::string instruction;     // LIBERO-style, e.g. "put the red cube in the bowl" (= instructions.front())
  std::vector<std::string> instructions;  // every wording an episode may get (one per episode, drawn from its seed)
  std::string skill;           // "pick_place", "push", "open_drawer", "close_drawer", "press_button", "stack" or "two_step"
  int n_subgoals = 1;          // 2 for the two-step tasks (= goals.size())
  int max_steps = 200;         // control steps at 20 Hz before the episode times out
  std::vector<Placement> placements;  // items on the table (distractors are added by VariationConfig)
  // Shuffled slots (tabletop-goal): slot_objects are assigned to slots in a random
  // permutation drawn from the seed, so where a colour stands is not fixed.
  std::vector<Placement> slots;       // item fields unused
  std::vector<Object> slot_objects;   // as many as slots
  Range drawer_opening;        // initial drawer opening (m)
  std::string success_rule;    // the predicate and its thresholds, in words
  std::vector<Subgoal> goals;  // the sub-goals, in the order the expert reaches them

  std::string suite = "tabletop";  // "tabletop" or "tabletop-goal"
  std::string family;              // the scene family (tabletop-goal); tasks of one family share their scene distribution
  // "train", "held_out_composition" (a colour-goal pair no training task has) or
  // "held_out_wording" (a training composition said only in words no training task uses).
  std::string split = "train";
  // A wrong object at a goal's place fails the task and ends the episode (tabletop-goal).
  bool exclusive = false;

  // One flag per sub-goal, evaluated from the state (false for an object sub-goal
  // whose place also holds a wrong object, when exclusive).
  std::vector<bool> subgoals(const WorldState& ws) const;
  // True when every sub-goal holds and no wrong object is at a goal's place.
  bool success(const WorldState& ws) const;
  // True when exclusive and an object no sub-goal sends there rests at a goal's place.
  bool wrong_object_at_goal(const WorldState& ws) const;
};

// Suite names, in a fixed order: "tabletop", "tabletop-goal".
const std::vector<std::string>& suite_names();
// The tasks of one suite in registry order; throws SimError naming the known suites.
const std::vector<TaskSpec>& suite_tasks(const std::string& suite);
// The ten tasks of the "tabletop" suite, in a fixed order.
const std::vector<TaskSpec>& tabletop_tasks();
// Every task of every suite: tabletop's ten first (indices 0-9, as in files
// written before the second suite), then tabletop-goal's.
const std::vector<TaskSpec>& all_tasks();
// Ids of a suite's tasks in registry order.
std::vector<std::string> task_ids(const std::string& suite = "tabletop");
// The task with that id (any suite); throws SimError listing the known ids when unknown.
const TaskSpec& find_task(const std::string& id);
// Index of a task id in all_tasks() (the task index of demonstration and rollout files); throws like find_task.
int task_index(const std::string& id);
// Resolves "all" (the suite's tasks), for tabletop-goal also "train" and
// "held_out" (its split), or a comma-separated id list of any suite's tasks;
// throws on an unknown or repeated id.
std::vector<std::string> resolve_task_list(const std::string& list, const std::string& suite = "tabletop");
// The suite of a task list: the suite of its tasks; throws SimError when they mix suites or the list is empty.
std::string suite_of(const std::vector<std::string>& task_ids);
// Every wording of every task whose split is not "train" (held-out compositions and wordings):
// what training data, renamed or not, must never contain.
std::vector<std::string> held_out_wordings();
// Every wording of every task with more than one sub-goal that moves an object (the two-plates
// tasks): renaming its colours would not rename its current sub-goal.
std::vector<std::string> multi_object_wordings();

// Samples an initial state (objects, fixtures, slot permutation, distractors,
// drawer, gripper, the episode's wording) from the task's ranges widened by the
// variation, rejecting overlaps. Tasks of one tabletop-goal family give the same
// scene for the same seed (only the wording differs).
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
