// The closed loop, written once: at every chunk step the policy encodes the
// observation, a chunk is sampled from the step's noise (plainly, or by an
// observer that samples it itself, e.g. GUARD's saliency pass), the observers
// see it, and n_action_steps actions execute. The monitored rollout
// (run_episode), the unmonitored evaluation (run_plain_episode) and the timed
// loops (time_loop) are this loop with different observers, so they execute the
// same chunks by construction.
#pragma once

#include <ATen/core/Tensor.h>

#include <cstdint>
#include <vector>

#include "guard/rollout/loop_policy.h"
#include "guard/sim/env.h"

namespace guard::rollout {

// What an observer sees of one chunk step.
struct ChunkStep {
  int t = 0;                          // chunk step within the episode
  std::uint64_t episode_seed = 0;
  const sim::Observation* obs = nullptr;  // the observation the chunk is generated from
  const EncodedObservation* enc = nullptr;
  at::Tensor noise;                   // (1, H, A) chunk_noise(episode_seed, t)
  at::Tensor chunk;                   // (1, H, A) the chunk to execute (policy space), once sampled
  std::vector<sim::Action> actions;   // its H simulator actions, once sampled
  double encode_ms = 0, sample_ms = 0, sim_ms = 0;  // this step's encode and sampling; the previous step's execution
};

class LoopObserver {
 public:
  virtual ~LoopObserver() = default;
  // Before chunk step t is generated (t > 0: chunk t-1 has executed); false ends the episode.
  virtual bool before_chunk(int t) { return true; }
  // May sample the chunk itself (return it, (1, H, A)); undefined: the loop samples it plainly.
  // The first observer that returns a chunk decides.
  virtual at::Tensor sample(ChunkStep& step) { return {}; }
  // The chunk is known and about to execute; false ends the episode before it executes.
  virtual bool before_execute(ChunkStep& step) { return true; }
  // After every executed action.
  virtual void after_action(const sim::Env& env) {}
};

struct LoopOptions {
  // > 0: actions are due every period (a robot's control rate): the loop sleeps until an
  // action is due, and an action ready after its tick is sent at once, the schedule slipping
  // by its lateness (the robot holds its last command meanwhile)
  double action_period_ms = 0;
};

struct LoopOutcome {
  int n_chunks = 0;      // chunk steps generated
  bool stopped = false;  // an observer ended the episode
  double late_ms = 0;    // paced: total lateness of actions past their tick
};

// Runs one episode from env.reset(episode_seed) until the environment is done or an observer stops it.
LoopOutcome run_closed_loop(LoopPolicy& policy, sim::Env& env, std::uint64_t episode_seed,
                            const std::vector<LoopObserver*>& observers, const LoopOptions& options = {});

}  // namespace guard::rollout
