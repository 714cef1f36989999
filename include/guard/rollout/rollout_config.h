// What a monitored rollout collection records: which GUARD variants (the
// paper's Table 2 and the embedding-target appendix), how many extra action
// samples for the baselines, frames, and how the work is split.
#pragma once

#include <cstdint>
#include <memory>
#include <string>
#include <vector>

#include "guard/probe/config.h"
#include "guard/sim/tasks.h"

namespace guard {
struct DetectorBundle;  // guard/detect/detector_bundle.h
}

namespace guard::rollout {

// A probe variant recorded next to the default one.
struct ProbeVariant {
  std::string name;            // HDF5 group name, e.g. "kv_top_10"
  double rho = 0.1;            // rho_vis = rho_lang
  SelectionMode selection = SelectionMode::kTop;
  bool embedding_target = false;  // saliency/ablation on the token embeddings instead of the KV cache
};

// The default variant first, then Table 2 (rho 30/50 % top, 10 % random/least)
// and the token-embedding target.
std::vector<ProbeVariant> default_variants();

// GUARD's calibration window for the tabletop suite (chunk steps, inclusive), the
// default of `guard rollout`, `guard eval-policy` and `guard demo`: the protocol
// scores each task on the chunk steps before its shortest episode, and only the
// steps after this window are monitored, so it must end early. Measured on the
// shipped policy (10 episodes per task, seed 0) with 4 actions per chunk, the
// shortest episodes have 5 (press_button) to 75 chunk steps: steps 0-1 leave every
// task >= 3 monitored steps, the median task ~14. ProbeConfig's own default (25-35)
// suits the paper's longer episodes.
inline constexpr int kTabletopCalibStart = 0, kTabletopCalibEnd = 1;
// Actions executed per chunk in `guard demo` (0: the policy's own n_action_steps).
// The shipped policy's own 8 (of a chunk of 10) leave press_button 3 and close_drawer
// 4 chunk steps in their shortest episodes, the median task 8: too few to monitor
// after any calibration window; 4 doubles every horizon.
inline constexpr int kTabletopNActionSteps = 4;

struct RolloutConfig {
  std::vector<std::string> tasks;         // task ids (sim::resolve_task_list)
  int episodes_per_task = 50;
  std::uint64_t seed = 0;                 // fixes resets, sampling noise and probe noise
  sim::VariationConfig variation = sim::VariationConfig::evaluation();
  int image_size = 64;
  // Episode length limit as a multiple of each task's own (TaskSpec::max_steps);
  // 1 = the benchmark's limits. Only eval-policy exposes it (a rollout file
  // does not record it).
  double horizon_scale = 1.0;
  // Paired scenes (eval-policy only, like horizon_scale): episode k of every task gets the reset
  // seed (and chunk noise) of episode k of the first task, so tasks of one tabletop-goal family
  // run on the same scenes and only the instruction differs (the grounding check).
  bool paired_scenes = false;
  ProbeConfig probe;                      // shared settings of every variant (rho/selection overridden)
  std::vector<ProbeVariant> variants = default_variants();
  // B extra chunks per step for FIPER/STAC (0 = none): 10, as SAFE evaluates STAC (STAC's own
  // paper used 32-256). Their sampling is the largest stage of a rollout (16 took ~40 %).
  int n_samples = 10;
  bool record_frames = false;             // store both camera frames of every chunk step
  // Online monitoring (guard rollout --detector): the detector reads the stream of the
  // variant whose probe settings equal its own, and every chunk step records q_t, tau_t
  // and the alarm. stop_on_alarm ends an episode at its first alarm (recorded as such;
  // the episode counts as not successful).
  std::shared_ptr<const DetectorBundle> detector;
  bool stop_on_alarm = false;
  // Seconds to wait after the last episode for a file another process holds (not part of the run).
  double busy_wait_s = 600;
  int shard_index = 0;                    // this process runs episodes with global index % n == i
  int shard_count = 1;

  // Every problem, one line each (empty when valid).
  std::vector<std::string> problems() const;
  // Throws std::invalid_argument listing every problem.
  void validate() const;
  // Total episodes over all shards.
  int total_episodes() const { return static_cast<int>(tasks.size()) * episodes_per_task; }
};

// The probe settings of one variant: config.probe with the variant's rho and selection.
ProbeConfig variant_probe_config(const RolloutConfig& config, const ProbeVariant& variant);

// The seed of episode `global_index` (same in every shard).
std::uint64_t episode_seed(std::uint64_t seed, int global_index);
// The reset seed eval-policy uses for episode `global_index`: episode_seed of it, or with
// paired_scenes of its index within its task.
std::uint64_t reset_seed(const RolloutConfig& config, int global_index);

}  // namespace guard::rollout
