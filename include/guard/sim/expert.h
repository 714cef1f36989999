// Scripted experts: one closed-loop waypoint controller per task that reads
// only what a policy could infer from its images and robot state (object and
// fixture poses, the gripper), never the success predicate or future noise.
#pragma once

#include <memory>
#include <string>

#include "guard/sim/env.h"
#include "guard/sim/grounding.h"
#include "guard/sim/world_state.h"

namespace guard::sim {

// A scripted expert for one task. Stateful (current skill and phase); call
// reset() at the start of every episode.
class Expert {
 public:
  virtual ~Expert() = default;
  // Forgets the progress of the previous episode.
  virtual void reset() = 0;
  // The action for the current state.
  virtual Action act(const WorldState& ws) = 0;
  // Name of the current skill and phase, e.g. "pick_place(red_cube):lift" (debugging).
  virtual std::string phase() const = 0;
};

// The expert of a task; throws SimError for an unknown task id.
std::unique_ptr<Expert> make_expert(const std::string& task_id);

// Result of one expert episode.
struct ExpertEpisode {
  bool success = false;
  int steps = 0;
  std::vector<Observation> observations;  // (T) observation before each action (only if record)
  std::vector<Action> actions;            // (T)
  std::vector<std::array<float, kGroundingDims>> grounding;  // (T) grounding_labels of the state before each action (only if record)
};

// Resets env with seed and runs the task's expert until done(). When record
// is false only success and steps are filled.
ExpertEpisode run_expert_episode(Env& env, Expert& expert, std::uint64_t seed, bool record);

}  // namespace guard::sim
