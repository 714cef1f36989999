#include "guard/rollout/policy_eval.h"

#include <ATen/Parallel.h>
#include <torch/torch.h>

#include <chrono>
#include <cstdio>
#include <nlohmann/json.hpp>
#include <sstream>

#include "guard/core/flow_sampler.h"
#include "guard/rollout/runner.h"
#include "rollout/episode_pool.h"

namespace guard::rollout {

PlainEpisode run_plain_episode(LoopPolicy& policy, const RolloutConfig& cfg, int global_index) {
  torch::NoGradGuard no_grad;
  sim::Env env(episode_env_config(cfg, global_index));
  const std::uint64_t seed = episode_seed(cfg.seed, global_index);
  const int K = policy.n_flow_steps();
  const int n_exec = policy.n_action_steps();
  const auto H = policy.head().chunk_size(), A = policy.head().action_dim();

  PlainEpisode e;
  e.global_index = global_index;
  sim::Observation obs = env.reset(seed);
  while (!env.done()) {
    const auto noise = chunk_noise(seed, e.n_chunks, H, A);  // as run_episode() draws it
    const EncodedObservation enc = policy.encode(obs);
    const auto chunk = sample_flow(policy.head(), enc.cache, noise, K);
    const auto actions = policy.to_env_actions(chunk, static_cast<int>(H));
    for (const auto& a : actions) e.executed_chunk.insert(e.executed_chunk.end(), a.begin(), a.end());
    for (int i = 0; i < std::min<int>(n_exec, static_cast<int>(actions.size())) && !env.done(); ++i)
      obs = env.step(actions[static_cast<std::size_t>(i)]);
    ++e.n_chunks;
  }
  e.length = env.steps();
  e.success = env.success();
  return e;
}

PolicyEvalResult evaluate_policy(LoopPolicy& policy, const RolloutConfig& cfg,
                                 const std::function<void(int, int, int)>& on_episode, int jobs) {
  cfg.validate();
  const auto t0 = std::chrono::steady_clock::now();
  PolicyEvalResult res;
  for (const auto& t : cfg.tasks) res.tasks.push_back({t, 0, 0, 0.0});
  std::vector<int> mine;
  for (int i = 0; i < cfg.total_episodes(); ++i)
    if (i % cfg.shard_count == cfg.shard_index) mine.push_back(i);
  const int total = static_cast<int>(mine.size());
  std::vector<double> length_sum(cfg.tasks.size(), 0.0);
  detail::run_episode_pool(
      mine, jobs,
      [&, threads = at::get_num_threads()](int i) {
        at::set_num_threads(threads);  // per-thread OpenMP setting: workers use the caller's
        return run_plain_episode(policy, cfg, i);
      },
      [&](int i, const PlainEpisode& e) {
        const auto slot = static_cast<std::size_t>(i / cfg.episodes_per_task);
        auto& ts = res.tasks[slot];
        length_sum[slot] += e.length;
        ++ts.episodes;
        ts.mean_length = length_sum[slot] / ts.episodes;
        ts.successes += e.success;
        ++res.episodes;
        res.successes += e.success;
        if (on_episode) on_episode(res.episodes, total, res.successes);
      });
  res.wall_s = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  return res;
}

std::string PolicyEvalResult::to_json() const {
  nlohmann::json j;
  j["tasks"] = nlohmann::json::array();
  for (const auto& t : tasks)
    j["tasks"].push_back({{"task", t.task},
                          {"episodes", t.episodes},
                          {"successes", t.successes},
                          {"success_rate", t.rate()},
                          {"mean_length", t.mean_length}});
  j["overall"] = {{"episodes", episodes}, {"successes", successes}, {"success_rate", rate()}};
  j["wall_s"] = wall_s;
  return j.dump(2);
}

std::string PolicyEvalResult::to_markdown() const {
  std::ostringstream os;
  os << "| task | successes | success rate | mean length (steps) |\n|---|---|---|---|\n";
  char buf[256];
  for (const auto& t : tasks) {
    std::snprintf(buf, sizeof buf, "| `%s` | %d/%d | %.0f %% | %.0f |\n", t.task.c_str(), t.successes, t.episodes,
                  100.0 * t.rate(), t.mean_length);
    os << buf;
  }
  std::snprintf(buf, sizeof buf, "| **all** | %d/%d | %.0f %% | |\n", successes, episodes, 100.0 * rate());
  os << buf;
  return os.str();
}

}  // namespace guard::rollout
