// Closed-loop timing with and without GUARD (see include/guard/rollout/loop_timing.h).
#include "guard/rollout/loop_timing.h"

#include <torch/torch.h>

#include <chrono>
#include <memory>
#include <stdexcept>

#include "guard/core/flow_sampler.h"
#include "guard/detect/guard_monitor.h"
#include "guard/rollout/closed_loop.h"
#include "guard/rollout/runner.h"

namespace guard::rollout {

const char* loop_monitor_name(LoopMonitor m) {
  switch (m) {
    case LoopMonitor::kNone: return "plain";
    case LoopMonitor::kSync: return "guard_sync";
    case LoopMonitor::kAsync: return "guard_async";
  }
  return "?";
}

namespace {

// GUARD in the loop, synchronously: the chunk comes from Monitor::step.
struct SyncGuard : LoopObserver {
  LoopPolicy& policy;
  Monitor monitor;
  int alarms = 0;
  SyncGuard(LoopPolicy& p, const DetectorBundle& b) : policy(p), monitor(b) {}
  at::Tensor sample(ChunkStep& step) override {
    const MonitorStep s = monitor.step(policy.head_for(*step.enc), step.enc->cache, step.noise);
    alarms += s.alarm;
    return s.actions;
  }
};

// GUARD off the control path: chunk t's probe runs on the worker while chunk t executes; its
// result is collected before chunk t + 1 is generated.
struct AsyncGuard : LoopObserver {
  LoopPolicy& policy;
  // the observation's own head (Pi0), alive until the result is collected; declared before
  // the monitor so that it outlives a worker still running when the observer goes
  std::shared_ptr<FlowActionHead> in_flight_head;
  AsyncMonitor monitor;
  bool in_flight = false;
  int alarms = 0;
  AsyncGuard(LoopPolicy& p, const DetectorBundle& b) : policy(p), monitor(b) {}
  bool before_chunk(int) override {
    if (in_flight) alarms += monitor.result().alarm;
    in_flight = false;
    in_flight_head.reset();
    return true;
  }
  bool before_execute(ChunkStep& step) override {
    in_flight_head = step.enc->head;
    monitor.submit(policy.head_for(*step.enc), step.enc->cache, step.noise);
    in_flight = true;
    return true;
  }
};

}  // namespace

LoopTiming time_loop(LoopPolicy& policy, const RolloutConfig& cfg, int n_episodes, const DetectorBundle* bundle,
                     LoopMonitor mode, double action_period_ms) {
  using Clock = std::chrono::steady_clock;
  if (mode != LoopMonitor::kNone && !bundle) throw std::invalid_argument("time_loop: GUARD modes need a detector");
  if (n_episodes > cfg.total_episodes())
    throw std::invalid_argument("time_loop: " + std::to_string(n_episodes) + " episodes asked, the config has " +
                                std::to_string(cfg.total_episodes()));
  torch::NoGradGuard ng;  // the probes switch autograd on where they need it
  std::unique_ptr<SyncGuard> sync;
  std::unique_ptr<AsyncGuard> async;
  std::vector<LoopObserver*> observers;
  if (mode == LoopMonitor::kSync) observers.push_back((sync = std::make_unique<SyncGuard>(policy, *bundle)).get());
  if (mode == LoopMonitor::kAsync) observers.push_back((async = std::make_unique<AsyncGuard>(policy, *bundle)).get());
  LoopOptions lo;
  lo.action_period_ms = action_period_ms;
  LoopTiming out;
  const auto t_all = Clock::now();
  for (int i = 0; i < n_episodes; ++i) {
    sim::Env env(episode_env_config(cfg, i));
    const std::uint64_t seed = episode_seed(cfg.seed, i);
    if (sync) sync->monitor.reset(seed);
    if (async) async->monitor.reset(seed);
    const LoopOutcome o = run_closed_loop(policy, env, seed, observers, lo);
    out.chunk_steps += o.n_chunks;
    out.late_ms += o.late_ms;
    out.actions += env.steps();
    out.lengths.push_back(o.n_chunks);
    ++out.episodes;
  }
  out.wall_ms = std::chrono::duration<double, std::milli>(Clock::now() - t_all).count();
  if (sync) out.alarms = sync->alarms;
  if (async) {
    out.alarms = async->alarms;
    out.waited_ms = async->monitor.waited_ms();
    out.waits = async->monitor.waits();
  }
  return out;
}

}  // namespace guard::rollout
