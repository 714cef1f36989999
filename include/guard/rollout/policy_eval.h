// Closed-loop success of a frozen policy without monitoring: the same
// episodes, resets and sampling noise as `guard rollout` with the same
// RolloutConfig (tasks, episodes, seed, variation, image size), so the
// per-task success table of a policy is also the success of its monitored
// rollout set. Behind `guard eval-policy`; the shipped policy's table.
#pragma once

#include <nlohmann/json.hpp>

#include <functional>
#include <string>
#include <vector>

#include "guard/rollout/loop_policy.h"
#include "guard/rollout/rollout_config.h"
#include "guard/sim/tasks.h"
#include "guard/sim/world_state.h"

namespace guard::rollout {

// One episode of the plain closed loop.
struct PlainEpisode {
  int global_index = 0;
  bool success = false;
  int length = 0;    // control steps
  int n_chunks = 0;  // policy calls
  // One flag per sub-goal of the task (TaskSpec::subgoals): met in the final
  // state, and met after some control step (a sub-goal can be undone later,
  // e.g. a cube knocked off its plate).
  std::vector<bool> subgoals_end, subgoals_ever;
  std::vector<float> executed_chunk;  // (n_chunks, H, 4) full chunks, as EpisodeRecord::executed_chunk
  sim::WorldState end_state;          // the world when the episode ended (why it failed)
  std::string instruction;            // the episode's wording
  bool wrong_object = false;          // ended with a wrong object at a goal's place (tabletop-goal)
  int first_grasped = -1;             // the first object held by both fingers (sim::Object), -1: none
  // The cube the instruction names first (its first object sub-goal) at some control step:
  // touched by a finger, held by both, lifted 2 cm above where it started (how far it got).
  bool named_touched = false, named_grasped = false, named_lifted = false;
};

// Where a failed episode stopped on its way to the goal, from the flags above (one of
// failure_phases(); "" for a success). In the order checked: a wrong object at a goal's
// place; a two-step task's first step met but not the second, or (a first step that moves
// no cube, the drawer) never met; a task naming no cube: "goal not reached"; another object
// grasped first; then the named cube's progress: never touched, touched but never grasped
// (pushed but not on the target, for a push), grasped but never lifted, lifted but not placed.
std::string failure_phase(const sim::TaskSpec& task, const PlainEpisode& e);
// Every phase failure_phase() returns, in that order.
const std::vector<std::string>& failure_phases();

// Runs episode `global_index` exactly as run_episode() executes it (same
// reset seed, same per-chunk noise, plain Euler sampling, no probes).
PlainEpisode run_plain_episode(LoopPolicy& policy, const RolloutConfig& config, int global_index);

struct TaskSuccess {
  std::string task;
  int episodes = 0, successes = 0;
  double mean_length = 0;  // control steps, over all episodes
  // Per sub-goal: episodes that end with it met, and episodes that met it at some
  // step (partial progress of the two-step tasks; for one-goal tasks [0] = successes).
  std::vector<int> subgoal_end, subgoal_ever;
  double rate() const { return episodes ? static_cast<double>(successes) / episodes : 0.0; }
};

// One episode's outcome and the world it ended in.
struct EpisodeOutcome {
  std::string task;
  std::uint64_t seed = 0;  // its reset seed
  PlainEpisode episode;    // without executed_chunk (not kept)
};

struct PolicyEvalResult {
  std::vector<TaskSuccess> tasks;  // config order
  std::vector<EpisodeOutcome> outcomes;  // every episode of the shard, by global index
  int episodes = 0, successes = 0;
  double wall_s = 0;
  double rate() const { return episodes ? static_cast<double>(successes) / episodes : 0.0; }
  // {"tasks": [{"task", "episodes", "successes", "success_rate", "mean_length",
  //   "subgoals_end", "subgoals_ever"}],
  //  "splits": {split: {"episodes", "successes", "success_rate", "wrong_object"}} (tabletop-goal),
  //  "overall": {"episodes", "successes", "success_rate"},
  //  "failure_phases": {"phases": [...], "by_skill": {skill: {"failures", phase: count}}, "all": {...}},
  //  "wall_s"}
  std::string to_json() const;
  // A markdown table: task | success | rate | mean length | sub-goals met at the
  // end (ever), the last for tasks with more than one sub-goal; then one row per
  // split of the tabletop-goal suite present (train, held-out compositions, held-out
  // wordings) and the overall row; then where the failures stopped: one row per skill
  // (and all), one column per phase that occurs.
  std::string to_markdown() const;
  // Failures per skill (in first-appearance order of the outcomes, then "all") and phase.
  nlohmann::json failure_phases_json() const;
  // One JSON object per line and episode: global_index, task, instruction, seed, success,
  // wrong_object, failure_phase (null for a success), first_grasped, named_touched / named_grasped /
  // named_lifted, length, n_chunks,
  // subgoals_end / subgoals_ever, and "end": the final world (tcp, gripper_opening,
  // drawer_opening, button_depth, every object on the table with pos and grasped, every
  // fixture with pos), to see how failures end without replaying them.
  std::string episodes_jsonl() const;
  // The grounding check over the tabletop-goal episodes whose instruction names a cube: per
  // split, how often the first object held is the named cube (of the episodes that grasped
  // anything; chance 1/4); with episodes_per_task > 0 (paired scenes: episode k of every task
  // on one scene), over pairs of tasks naming different cubes for the same place on one scene
  // where the first followed its words, how often the second followed its own. Null when no
  // such episode.
  nlohmann::json grounding_json(int episodes_per_task = 0) const;
};

// Every episode of this shard (global index % shard_count == shard_index) on
// `jobs` threads sharing the policy; on_episode after each one (done, total,
// running successes). The result does not depend on jobs.
PolicyEvalResult evaluate_policy(LoopPolicy& policy, const RolloutConfig& config,
                                 const std::function<void(int done, int total, int successes)>& on_episode = {},
                                 int jobs = 1);

// Open-loop check on demonstrations (the closed loop's complement: is a low
// success the policy's imitation error or what its errors lead to?). At every
// stride-th frame of up to max_demos_per_task demos of each task, the policy's
// chunk from that observation (seeded noise) is compared with the expert's next
// n_action_steps actions, in the simulator's action units ([-1, 1]).
struct OpenLoopTaskError {
  std::string task;
  int frames = 0;
  double mse_move = 0;        // mean squared error of dx, dy, dz over the executed steps
  double mse_move_first = 0;  // the same for the first action only
  double grip_agreement = 0;  // share of executed steps whose grip sign matches the expert's
  double expert_move_sq = 0;  // mean squared dx, dy, dz of the expert (the scale of mse_move)
  // mse_move when the camera frames come from another demo of the same task at the
  // same progress (state and instruction unchanged): close to mse_move when the
  // policy ignores what it sees. NaN when the task has a single demo.
  double mse_move_other_images = 0;
};

struct OpenLoopResult {
  std::vector<OpenLoopTaskError> tasks;  // in the file's first-appearance order
  OpenLoopTaskError all;                 // task "all": every frame
  int n_action_steps = 0;
  // {"n_action_steps", "tasks": [{"task", "frames", "mse_move", "mse_move_first", "mse_move_other_images",
  //   "grip_agreement", "expert_move_sq"}], "all": {...}}
  std::string to_json() const;
  // A markdown table, one row per task and the "all" row.
  std::string to_markdown() const;
};

// Throws naming the file when it has no demos or a demo does not fit the policy.
OpenLoopResult open_loop_error(LoopPolicy& policy, const std::string& demos_path, int stride, std::uint64_t seed,
                               int max_demos_per_task);

}  // namespace guard::rollout
