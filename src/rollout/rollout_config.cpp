#include "guard/core/problems.h"
#include "guard/rollout/rollout_config.h"

#include <cmath>
#include <set>
#include <sstream>
#include <stdexcept>

#include "guard/probe/guard_probe.h"

namespace guard::rollout {

std::vector<ProbeVariant> default_variants() {
  return {
      {"kv_top_10", 0.1, SelectionMode::kTop, false},
      {"kv_top_30", 0.3, SelectionMode::kTop, false},
      {"kv_top_50", 0.5, SelectionMode::kTop, false},
      {"kv_random_10", 0.1, SelectionMode::kRandom, false},
      {"kv_least_10", 0.1, SelectionMode::kLeast, false},
      {"emb_top_10", 0.1, SelectionMode::kTop, true},
  };
}

std::vector<std::string> RolloutConfig::problems() const {
  std::vector<std::string> out;
  auto add = [&](const std::string& s) { out.push_back("rollout config: " + s); };
  if (tasks.empty()) add("tasks is empty, expected at least one task id");
  for (const auto& t : tasks) {
    try {
      sim::find_task(t);
    } catch (const std::exception& e) {
      add(e.what());
    }
  }
  try {
    if (!tasks.empty()) sim::suite_of(tasks);
  } catch (const std::exception& e) {
    if (out.empty()) add(e.what());  // unknown ids were named above
  }
  if (episodes_per_task < 1) add("episodes_per_task = " + std::to_string(episodes_per_task) + ", expected >= 1");
  if (!(horizon_scale > 0) || !std::isfinite(horizon_scale))
    add("horizon_scale = " + std::to_string(horizon_scale) + ", expected a finite value > 0");
  if (n_samples < 0) add("n_samples = " + std::to_string(n_samples) + ", expected >= 0");
  if (shard_count < 1 || shard_index < 0 || shard_index >= shard_count) {
    std::ostringstream os;
    os << "shard " << shard_index << "/" << shard_count << ", expected 0 <= i < n";
    add(os.str());
  }
  if (variants.empty()) add("variants is empty, expected at least the default GUARD probe");
  if (stop_on_alarm && !detector) add("stop_on_alarm needs a detector (--detector DIR)");
  std::set<std::string> names;
  for (const auto& v : variants) {
    if (!names.insert(v.name).second) add("variant name '" + v.name + "' repeated");
    if (v.name.empty()) add("a variant has an empty name");
    for (const auto& p : variant_probe_config(*this, v).problems()) add("variant " + v.name + ": " + p);
    if (v.embedding_target && v.selection == SelectionMode::kRandom)
      add("variant " + v.name + ": the embedding target supports top and least selection only");
  }
  for (const auto& p : variation.problems()) add(p);
  return out;
}

void RolloutConfig::validate() const { throw_if_problems(problems()); }

ProbeConfig variant_probe_config(const RolloutConfig& config, const ProbeVariant& variant) {
  ProbeConfig pc = config.probe;
  pc.rho_vis = pc.rho_lang = variant.rho;
  pc.selection = variant.selection;
  return pc;
}

std::uint64_t episode_seed(std::uint64_t seed, int global_index) {
  return mix_seed(seed, static_cast<std::uint64_t>(global_index) + 0x5eed);
}

std::uint64_t reset_seed(const RolloutConfig& config, int global_index) {
  return episode_seed(config.seed, config.paired_scenes ? global_index % config.episodes_per_task : global_index);
}

}  // namespace guard::rollout
