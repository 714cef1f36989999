// Scripted experts: one closed-loop waypoint controller per task that reads
// only what a policy could infer from its images and robot state (object and
// fixture poses, the gripper), never the success predicate or future noise.
#pragma once

#include <functional>
#include <memory>
#include <string>
#include <vector>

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
  int handover = 0;         // takeover episodes: control steps the lead executed before the recorded part
  bool lead_ended = false;  // takeover episodes: the episode ended while the lead drove (nothing recorded)
};

// Resets env with seed and runs the task's expert until done(). When record
// is false only success and steps are filled.
ExpertEpisode run_expert_episode(Env& env, Expert& expert, std::uint64_t seed, bool record);

// Another controller that drives the start of a takeover episode (a policy: demonstrations
// from the states it reaches, as DAgger / HG-DAgger's expert interventions). Given the
// current observation, the control steps taken and the episode seed, it returns the actions
// to execute next; an empty vector hands the episode to the expert.
using EpisodeLead = std::function<std::vector<Action>(const Observation& obs, int step, std::uint64_t seed)>;

// Resets env with seed and lets `lead` drive until it hands over; the expert is shown the
// state before every lead action (its act() result is dropped), so its skill and phase
// follow what happened (a placed first cube, a failed grasp). From the handover the expert
// runs to done(), and only its part is recorded as run_expert_episode records it (obs[0] is
// the observation at the handover). ep.handover counts the lead's control steps; when the
// episode ends while the lead drives (it succeeded, moved a wrong object, ran out of steps)
// ep.lead_ended is set, ep.success is false and nothing is recorded.
ExpertEpisode run_takeover_episode(Env& env, Expert& expert, std::uint64_t seed, const EpisodeLead& lead);

}  // namespace guard::sim
