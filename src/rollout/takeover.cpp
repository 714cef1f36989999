// Takeover demonstrations (include/guard/rollout/takeover.h).
#include "guard/rollout/takeover.h"

#include <torch/torch.h>

#include <algorithm>
#include <stdexcept>

#include <nlohmann/json.hpp>

#include "guard/core/flow_sampler.h"
#include "guard/rollout/runner.h"

namespace guard::rollout {

namespace {
void check(const TakeoverOptions& o, int n) {
  if (n < 1) throw std::invalid_argument("takeover: the policy executes " + std::to_string(n) + " actions per chunk (expected >= 1)");
  const int first = (std::max(o.min_step, 0) + n - 1) / n * n;
  if (o.min_step < 0 || first > o.max_step)
    throw std::invalid_argument("takeover: handover range [" + std::to_string(o.min_step) + ", " + std::to_string(o.max_step) +
                                "] holds no multiple of " + std::to_string(n) + " actions per chunk");
}

// SplitMix64 of the seed: the handover draw, independent of every stream the episode uses.
std::uint64_t mix(std::uint64_t z) {
  z += 0x9e3779b97f4a7c15ull;
  z = (z ^ (z >> 30)) * 0xbf58476d1ce4e5b9ull;
  z = (z ^ (z >> 27)) * 0x94d049bb133111ebull;
  return z ^ (z >> 31);
}
}  // namespace

int takeover_step(std::uint64_t episode_seed, const TakeoverOptions& o, int n) {
  check(o, n);
  const int first = (o.min_step + n - 1) / n, last = o.max_step / n;  // in chunks
  const auto k = static_cast<int>(mix(episode_seed ^ 0x74616b656f766572ull) % static_cast<std::uint64_t>(last - first + 1));
  return (first + k) * n;
}

sim::EpisodeLead policy_lead(LoopPolicy& policy, const TakeoverOptions& options) {
  check(options, policy.n_action_steps());
  return [&policy, options](const sim::Observation& obs, int step, std::uint64_t seed) -> std::vector<sim::Action> {
    const int n = policy.n_action_steps();
    if (step >= takeover_step(seed, options, n)) return {};
    const auto H = policy.chunk_size(), A = policy.action_dim();
    torch::NoGradGuard ng;
    const EncodedObservation enc = policy.encode(obs);
    const at::Tensor chunk = sample_flow(policy.head_for(enc), enc.cache, chunk_noise(seed, step / n, H, A), policy.n_flow_steps());
    std::vector<sim::Action> actions = policy.to_env_actions(chunk, static_cast<int>(H));
    actions.resize(std::min<std::size_t>(actions.size(), static_cast<std::size_t>(n)));
    return actions;
  };
}

std::string policy_lead_json(LoopPolicy& policy, const TakeoverOptions& options) {
  const std::string id = policy.identity();
  return nlohmann::json({{"policy", id.empty() ? "unidentified" : id},
                         {"gripper", gripper_mode_name(policy.gripper_mode())},
                         {"n_action_steps", policy.n_action_steps()},
                         {"handover", {options.min_step, options.max_step}}})
      .dump();
}

}  // namespace guard::rollout
