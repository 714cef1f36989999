// Takeover demonstrations (DAgger-style data aggregation): a policy drives the start of
// an episode, the scripted expert takes over at a step drawn from the episode seed, and
// only the expert's part is recorded (sim::run_takeover_episode). The states the expert
// starts from are those the policy reaches (a descent beside the cube, a missed grasp), so
// the recorded actions show how to recover from them, which the expert's own episodes
// never contain.
#pragma once

#include <cstdint>
#include <string>

#include "guard/rollout/loop_policy.h"
#include "guard/sim/expert.h"

namespace guard::rollout {

// Where the handover may fall: a control step uniform over the multiples of the policy's
// n_action_steps in [min_step, max_step] (whole chunks execute before it).
struct TakeoverOptions {
  int min_step = 4;
  int max_step = 120;
};

// The handover step of an episode (deterministic in the seed; a multiple of n_action_steps,
// the first one >= min_step, at most max_step).
int takeover_step(std::uint64_t episode_seed, const TakeoverOptions& options, int n_action_steps);

// The lead: the policy's closed loop as run_plain_episode runs it (chunk t sampled from
// chunk_noise(seed, t), its first n_action_steps actions executed, the policy's grip mode)
// until takeover_step. The policy must outlive the lead; one lead per thread.
sim::EpisodeLead policy_lead(LoopPolicy& policy, const TakeoverOptions& options);

// {"policy": identity, "gripper", "n_action_steps", "handover": [min, max]}: the
// DemoCollectConfig::lead_json of a takeover collection.
std::string policy_lead_json(LoopPolicy& policy, const TakeoverOptions& options);

}  // namespace guard::rollout
