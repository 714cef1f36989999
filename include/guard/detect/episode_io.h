// HDF5 storage of episode sets (layout in docs/detect.md; readable with h5py).
//
//   /                      attrs: format = "guard.episode_set", version = 1,
//                                 n_features = F, n_episodes = N,
//                                 feature_names = JSON list of F strings
//   /episodes/<id>/        attrs: index (file order), task_id, failed (0/1), complete = 1
//   /episodes/<id>/x       float32 (T, F) features
//   /episodes/<id>/calib   uint8 (T,) calibration flags c_t
#pragma once

#include <string>

#include "guard/detect/episode.h"

namespace guard {

// Options of read_episode_set.
struct EpisodeReadOptions {
  bool skip_incomplete = false;  // skip episode groups without the commit marker instead of failing
};

// Writes the set (validated first) to `path`, replacing the file. Throws naming the problem.
void write_episode_set(const std::string& path, const EpisodeSet& set);

// Reads a set written by write_episode_set; every error names the file, the episode and the
// field (missing, wrong dtype/shape, incomplete group, count mismatch, invalid values).
EpisodeSet read_episode_set(const std::string& path, const EpisodeReadOptions& options = {});

// Which stream of a rollout file (docs/rollout.md, format "guard-rollouts") becomes an episode set.
struct RolloutStreamOptions {
  std::string dataset = "guard/kv_top_10/features";        // per-episode (T, ...) dataset; trailing dims flatten into F
  std::string calib_dataset = "guard/kv_top_10/features";  // where c_t is read ("" = no calibration flags)
  int calib_column = 5;                                    // column of c_t in calib_dataset
  bool skip_incomplete = true;                             // groups without the commit marker are skipped
};

// Reads one recorded stream of every episode of a rollout file as an episode set: id = group
// name, task_id, failed = !success, x = the dataset (float32 or float64, as float32), c_t from
// calib_dataset. Errors name the file, the episode and the field.
EpisodeSet read_rollout_stream(const std::string& path, const RolloutStreamOptions& options = {});

}  // namespace guard
