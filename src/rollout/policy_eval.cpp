#include "guard/rollout/policy_eval.h"

#include <ATen/Parallel.h>
#include <torch/torch.h>

#include <chrono>
#include <cstdio>
#include <nlohmann/json.hpp>
#include <map>
#include <sstream>
#include <stdexcept>

#include "guard/core/flow_sampler.h"
#include "guard/rollout/runner.h"
#include "guard/sim/demos.h"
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

OpenLoopResult open_loop_error(LoopPolicy& policy, const std::string& demos_path, int stride, std::uint64_t seed,
                               int max_demos_per_task) {
  if (stride < 1) throw std::invalid_argument("open-loop check: stride must be >= 1");
  torch::NoGradGuard no_grad;
  const auto names = sim::list_demos(demos_path);
  if (names.empty()) throw std::runtime_error(demos_path + ": no complete demos (data/demo_<i> groups)");
  const int K = policy.n_flow_steps(), n_exec = policy.n_action_steps();
  const auto H = policy.head().chunk_size(), A = policy.head().action_dim();
  struct Acc {
    int frames = 0, steps = 0, grip_ok = 0;
    double move = 0, move_first = 0, expert = 0;
  };
  std::vector<std::string> order;
  std::map<std::string, Acc> acc;
  std::map<std::string, int> demos_used;
  Acc total;
  std::uint64_t frame_index = 0;
  for (const auto& name : names) {
    // the task from the attributes first: demos beyond max_demos_per_task are never read
    if (max_demos_per_task > 0 && demos_used[sim::read_demo_task_id(demos_path, name)] >= max_demos_per_task) continue;
    const auto d = sim::read_demo(demos_path, name);
    ++demos_used[d.task_id];
    if (!acc.count(d.task_id)) order.push_back(d.task_id);
    auto& a = acc[d.task_id];
    const std::size_t frame = static_cast<std::size_t>(d.height) * d.width * 3;
    for (int t = 0; t < d.steps; t += stride, ++frame_index) {
      sim::Observation obs;
      obs.height = d.height, obs.width = d.width, obs.instruction = d.instruction;
      obs.agentview_rgb.assign(d.agentview_rgb.begin() + t * frame, d.agentview_rgb.begin() + (t + 1) * frame);
      obs.eye_in_hand_rgb.assign(d.eye_in_hand_rgb.begin() + t * frame, d.eye_in_hand_rgb.begin() + (t + 1) * frame);
      for (std::size_t k = 0; k < obs.robot_state.size(); ++k)
        obs.robot_state[k] = d.robot_state[static_cast<std::size_t>(t) * obs.robot_state.size() + k];
      const auto noise = chunk_noise(seed, static_cast<int>(frame_index), H, A);
      const auto enc = policy.encode(obs);
      const auto chunk = sample_flow(policy.head(), enc.cache, noise, K);
      const auto actions = policy.to_env_actions(chunk, n_exec);
      const int n = std::min<int>(n_exec, d.steps - t);
      for (int i = 0; i < n; ++i) {
        const float* e = d.actions.data() + static_cast<std::size_t>(t + i) * 4;
        const auto& p = actions[static_cast<std::size_t>(i)];
        double se = 0, ee = 0;
        for (int k = 0; k < 3; ++k) {
          const double diff = static_cast<double>(p[k]) - e[k], ek = e[k];
          se += diff * diff, ee += ek * ek;
        }
        for (Acc* x : {&a, &total}) {
          x->move += se / 3, x->expert += ee / 3, ++x->steps;
          x->grip_ok += (p[3] > 0) == (e[3] > 0);
          if (i == 0) x->move_first += se / 3;
        }
      }
      ++a.frames, ++total.frames;
    }
  }
  auto finish = [](const std::string& task, const Acc& x) {
    OpenLoopTaskError r;
    r.task = task;
    r.frames = x.frames;
    if (x.steps) r.mse_move = x.move / x.steps, r.grip_agreement = static_cast<double>(x.grip_ok) / x.steps,
                 r.expert_move_sq = x.expert / x.steps;
    if (x.frames) r.mse_move_first = x.move_first / x.frames;
    return r;
  };
  OpenLoopResult res;
  res.n_action_steps = n_exec;
  for (const auto& t : order) res.tasks.push_back(finish(t, acc[t]));
  res.all = finish("all", total);
  return res;
}

namespace {
nlohmann::json open_loop_row(const OpenLoopTaskError& t) {
  return {{"task", t.task}, {"frames", t.frames}, {"mse_move", t.mse_move}, {"mse_move_first", t.mse_move_first},
          {"grip_agreement", t.grip_agreement}, {"expert_move_sq", t.expert_move_sq}};
}
}  // namespace

std::string OpenLoopResult::to_json() const {
  nlohmann::json j;
  j["n_action_steps"] = n_action_steps;
  j["tasks"] = nlohmann::json::array();
  for (const auto& t : tasks) j["tasks"].push_back(open_loop_row(t));
  j["all"] = open_loop_row(all);
  return j.dump(2);
}

std::string OpenLoopResult::to_markdown() const {
  std::ostringstream os;
  os << "| task | frames | move MSE (executed " << n_action_steps
     << ") | move MSE (first) | expert mean move^2 | grip sign agreement |\n|---|---|---|---|---|---|\n";
  auto row = [&](const OpenLoopTaskError& t, const std::string& label) {
    char buf[256];
    std::snprintf(buf, sizeof buf, "| %s | %d | %.4f | %.4f | %.4f | %.1f %% |\n", label.c_str(), t.frames, t.mse_move,
                  t.mse_move_first, t.expert_move_sq, 100.0 * t.grip_agreement);
    os << buf;
  };
  for (const auto& t : tasks) row(t, "`" + t.task + "`");
  row(all, "**all**");
  return os.str();
}

}  // namespace guard::rollout
