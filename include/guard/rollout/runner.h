// The monitored closed loop: the simulator renders, the frozen policy encodes
// and samples a chunk with GUARD's saliency pass, every probe variant
// observes the same policy call, the baselines' extra samples are drawn, and
// n_action_steps actions are executed. Episodes are written to HDF5 one group
// each, crash-consistently (guard/io/record_store.h), committed per episode;
// --resume checks the run fingerprint, skips complete episodes and removes
// what a killed run left; shards split the episodes by global index.
#pragma once

#include <cstdint>
#include <functional>
#include <string>
#include <vector>

#include "guard/rollout/episode_record.h"
#include "guard/rollout/loop_policy.h"
#include "guard/rollout/rollout_config.h"

namespace guard::rollout {

// Runs episode `global_index` of the collection (task = index / episodes_per_task).
EpisodeRecord run_episode(LoopPolicy& policy, const RolloutConfig& config, int global_index);

// The simulator settings of episode `global_index` (its task, the collection's image size and variation).
sim::EnvConfig episode_env_config(const RolloutConfig& config, int global_index);
// The seed of chunk step t of an episode; stream 1 of it is the executed chunk's noise
// (chunk_noise), stream 2 the baselines' extra samples.
std::uint64_t chunk_step_seed(std::uint64_t episode_seed, int t);
// The sampling noise (1, H, A) of the chunk executed at step t: the one source of it for
// the monitored loop and the unmonitored evaluation, so both execute the same chunks.
at::Tensor chunk_noise(std::uint64_t episode_seed, int t, std::int64_t H, std::int64_t A);

// Format version of a rollout file: 2 adds the run fingerprint and the shard.
inline constexpr int kRolloutFormatVersion = 2;

// The run fingerprint (JSON text) a rollout file records: every setting that
// changes an episode (suite, tasks, episodes per task, seed, variation, image
// size, frames, extra samples, probe variants and settings, the policy's
// identity, n_action_steps, K, libtorch threads). --resume refuses a file whose
// fingerprint differs. Worker jobs are left out: episodes do not depend on them.
std::string rollout_fingerprint(LoopPolicy& policy, const RolloutConfig& config);
// "key (file <value>, this run <value>)" for every top-level key whose values differ.
std::vector<std::string> fingerprint_differences(const std::string& stored, const std::string& wanted);

// Progress of a collection, passed to the callback after every episode.
struct Progress {
  int done = 0;          // episodes finished by this process (including resumed ones)
  int total = 0;         // episodes of this shard
  int successes = 0;     // among done
  int resumed = 0;       // of done, found complete in the file at the start
  double elapsed_s = 0;  // wall time of this process
  int unwritten = 0;     // finished episodes waiting for the file (another process holds it open)
  const EpisodeRecord* last = nullptr;  // null for resumed episodes
};

// One progress-bar line: "[####....] done/total episodes, success x %, t s, ~eta s left"
// (the eta counts only episodes run by this process).
std::string progress_line(const Progress& p);

// Totals of a collection.
struct CollectionSummary {
  int episodes = 0, successes = 0, resumed = 0, dropped_incomplete = 0;
  double stage_ms[kNumTimings] = {0, 0, 0, 0, 0};  // summed over chunk steps
  int chunk_steps = 0;
  double wall_s = 0;
};

// Collects this shard's episodes into out_path (created, or appended to with
// resume). `jobs` worker threads share the policy (its calls must be
// thread-safe, as SmolVlaLoopPolicy's are); each episode is the same for any
// jobs, only the order of the groups in the file differs, and a kill loses at
// most the `jobs` episodes in flight. While another process holds the file
// (a reader), finished episodes wait in memory (Progress::unwritten) and are
// written when it lets go; still held config.busy_wait_s after the last
// episode, they go to "<out>.unwritten-<pid>.h5" and the call throws. Throws std::invalid_argument on a bad
// config and io::Hdf5Error on a file whose header does not match the config.
CollectionSummary collect_rollouts(LoopPolicy& policy, const RolloutConfig& config, const std::string& out_path,
                                   bool resume, const std::function<void(const Progress&)>& on_progress = {},
                                   int jobs = 1);

// The camera frames of every chunk step of a recorded episode, by replaying
// its executed actions (the first n_action_steps of each chunk) from its reset
// seed in the simulator, which is deterministic bit for bit: equal to the
// frames `record_frames` would have stored. `variation` is the collection's
// (the file's "variation" attribute). Throws when the replay ends before the
// record does (a different simulator build or variation).
struct EpisodeFrames {
  int image_size = 0;
  std::vector<std::vector<std::uint8_t>> agentview, eye_in_hand;  // n_chunks x (S*S*3), top row first
};
EpisodeFrames replay_frames(const EpisodeRecord& record, const sim::VariationConfig& variation);

// Joins shard files (same collection) into out_path, written under a temporary
// name and renamed when complete; throws naming the problem when a file is
// missing, the headers or fingerprints differ, a global index appears twice,
// a shard of the split is absent or an episode of the run is missing (a shard
// cut short: finish it with --resume).
int merge_rollouts(const std::vector<std::string>& shards, const std::string& out_path);

}  // namespace guard::rollout
