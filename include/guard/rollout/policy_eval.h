// Closed-loop success of a frozen policy without monitoring: the same
// episodes, resets and sampling noise as `guard rollout` with the same
// RolloutConfig (tasks, episodes, seed, variation, image size), so the
// per-task success table of a policy is also the success of its monitored
// rollout set. Behind `guard eval-policy`; the shipped policy's table.
#pragma once

#include <functional>
#include <string>
#include <vector>

#include "guard/rollout/loop_policy.h"
#include "guard/rollout/rollout_config.h"

namespace guard::rollout {

// One episode of the plain closed loop.
struct PlainEpisode {
  int global_index = 0;
  bool success = false;
  int length = 0;    // control steps
  int n_chunks = 0;  // policy calls
  std::vector<float> executed_chunk;  // (n_chunks, H, 4) full chunks, as EpisodeRecord::executed_chunk
};

// Runs episode `global_index` exactly as run_episode() executes it (same
// reset seed, same per-chunk noise, plain Euler sampling, no probes).
PlainEpisode run_plain_episode(LoopPolicy& policy, const RolloutConfig& config, int global_index);

struct TaskSuccess {
  std::string task;
  int episodes = 0, successes = 0;
  double mean_length = 0;  // control steps, over all episodes
  double rate() const { return episodes ? static_cast<double>(successes) / episodes : 0.0; }
};

struct PolicyEvalResult {
  std::vector<TaskSuccess> tasks;  // config order
  int episodes = 0, successes = 0;
  double wall_s = 0;
  double rate() const { return episodes ? static_cast<double>(successes) / episodes : 0.0; }
  // {"tasks": [{"task", "episodes", "successes", "success_rate", "mean_length"}],
  //  "overall": {"episodes", "successes", "success_rate"}, "wall_s"}
  std::string to_json() const;
  // A markdown table: task | success | rate | mean length, then the overall row.
  std::string to_markdown() const;
};

// Every episode of this shard (global index % shard_count == shard_index) on
// `jobs` threads sharing the policy; on_episode after each one (done, total,
// running successes). The result does not depend on jobs.
PolicyEvalResult evaluate_policy(LoopPolicy& policy, const RolloutConfig& config,
                                 const std::function<void(int done, int total, int successes)>& on_episode = {},
                                 int jobs = 1);

}  // namespace guard::rollout
