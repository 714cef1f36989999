// The control loop's wall clock with and without GUARD, on the same episodes:
// plain (the policy samples, the simulator executes), GUARD synchronous (the
// chunk comes from Monitor::step: saliency pass, probe, detector before the
// chunk executes) and GUARD asynchronous (AsyncMonitor: the probe of chunk t
// runs on a worker while chunk t executes; its alarm is collected before chunk
// t + 1 is generated). action_period_ms > 0 paces every executed action to a
// robot's control period (the simulator itself is far faster than real time);
// then what GUARD can cost is lateness: as in LeRobot's fixed-rate loop, a
// chunk is generated when the previous chunk's last action has executed, so
// its first action is late by the generation time (and, synchronously, by
// GUARD's probe); the asynchronous monitor probes while the chunk executes.
#pragma once

#include <string>
#include <vector>

#include "guard/detect/detector_bundle.h"
#include "guard/rollout/loop_policy.h"
#include "guard/rollout/rollout_config.h"

namespace guard::rollout {

enum class LoopMonitor { kNone, kSync, kAsync };
const char* loop_monitor_name(LoopMonitor m);

struct LoopTiming {
  int episodes = 0, chunk_steps = 0, actions = 0;
  double wall_ms = 0;      // the whole loop, episodes included
  double waited_ms = 0;    // async: time the loop blocked on a result
  int waits = 0;           // async: chunk steps whose result was not ready in time
  int alarms = 0;          // chunk steps that alarmed
  double late_ms = 0;      // paced: total lateness of actions past their tick (the robot held its command)
  std::vector<int> lengths;  // chunk steps per episode (equal across modes: the same chunks execute)
};

// Runs episodes 0 .. n_episodes - 1 of config (task = index / episodes_per_task);
// bundle may be null for kNone. No alarm stops an episode.
LoopTiming time_loop(LoopPolicy& policy, const RolloutConfig& config, int n_episodes, const DetectorBundle* bundle,
                     LoopMonitor mode, double action_period_ms);

}  // namespace guard::rollout
