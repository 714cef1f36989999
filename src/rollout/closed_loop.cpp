// The closed loop (see include/guard/rollout/closed_loop.h).
#include "guard/rollout/closed_loop.h"

#include <torch/torch.h>

#include <algorithm>
#include <chrono>
#include <thread>

#include "guard/core/flow_sampler.h"
#include "guard/rollout/runner.h"

namespace guard::rollout {

LoopOutcome run_closed_loop(LoopPolicy& policy, sim::Env& env, std::uint64_t episode_seed,
                            const std::vector<LoopObserver*>& observers, const LoopOptions& options) {
  using Clock = std::chrono::steady_clock;
  auto ms_since = [](Clock::time_point a) { return std::chrono::duration<double, std::milli>(Clock::now() - a).count(); };
  const int K = policy.n_flow_steps();
  const int n_exec = policy.n_action_steps();
  const auto H = policy.chunk_size(), A = policy.action_dim();
  LoopOutcome out;
  auto t_sim = Clock::now();
  sim::Observation obs = env.reset(episode_seed);
  double sim_ms = ms_since(t_sim);
  // pacing (as LeRobot's fixed-rate control loop): each action executes for one period and
  // the next is due when it ends; the next chunk is generated when the previous chunk's last
  // action has ended, so its first action is late by the generation time (and by GUARD's
  // probe when it runs synchronously); a late action is sent at once and the schedule slips
  Clock::time_point tick;
  bool ticking = false;
  // the observers see a last before_chunk on every way out (e.g. an async probe's result is collected)
  auto finish = [&] {
    for (auto* o : observers) o->before_chunk(out.n_chunks);
    return out;
  };
  for (int t = 0; !env.done(); ++t) {
    for (auto* o : observers)
      if (!o->before_chunk(t)) {
        out.stopped = true;
        return out;  // the observer that ended it has seen this step's before_chunk
      }
    ChunkStep step;
    step.t = t;
    step.episode_seed = episode_seed;
    step.obs = &obs;
    step.sim_ms = sim_ms;
    auto t0 = Clock::now();
    const EncodedObservation enc = policy.encode(obs);
    step.encode_ms = ms_since(t0);
    step.enc = &enc;
    step.noise = chunk_noise(episode_seed, t, H, A);
    t0 = Clock::now();
    for (auto* o : observers) {
      step.chunk = o->sample(step);
      if (step.chunk.defined()) break;
    }
    if (!step.chunk.defined()) {
      torch::NoGradGuard ng;
      step.chunk = sample_flow(policy.head_for(enc), enc.cache, step.noise, K);
    }
    step.sample_ms = ms_since(t0);
    step.actions = policy.to_env_actions(step.chunk, static_cast<int>(H));
    out.n_chunks = t + 1;
    bool go = true;
    for (auto* o : observers) go = o->before_execute(step) && go;
    if (!go) {
      out.stopped = true;
      return finish();
    }
    t_sim = Clock::now();
    for (int i = 0; i < std::min<int>(n_exec, static_cast<int>(step.actions.size())) && !env.done(); ++i) {
      if (options.action_period_ms > 0) {  // the action is due at `tick`
        const auto now = Clock::now();
        if (!ticking) {
          tick = now;
          ticking = true;
        } else if (now > tick) {
          out.late_ms += std::chrono::duration<double, std::milli>(now - tick).count();
          tick = now;
        }
      }
      obs = env.step(step.actions[static_cast<std::size_t>(i)]);
      for (auto* o : observers) o->after_action(env);
      if (options.action_period_ms > 0) {  // it executes for one period; the next is due then
        tick += std::chrono::microseconds(static_cast<long long>(options.action_period_ms * 1000));
        std::this_thread::sleep_until(tick);
      }
    }
    sim_ms = ms_since(t_sim);
  }
  return finish();
}

}  // namespace guard::rollout
