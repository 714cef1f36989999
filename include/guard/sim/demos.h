// Expert demonstrations in the robomimic/LIBERO HDF5 layout:
//
//   data/                       attrs: suite, env_args (JSON), tasks (JSON), total, format_version,
//                                      lead (JSON, takeover files only: what drove the episodes' start)
//     demo_<i>/                 attrs: task_id, instruction, seed, attempt, num_samples,
//                                      env_config (JSON), success, complete (commit marker, written last),
//                                      handover (takeover files only: control steps the lead drove)
//       obs/agentview_rgb       (T, H, W, 3) uint8, gzip
//       obs/eye_in_hand_rgb     (T, H, W, 3) uint8, gzip
//       obs/robot_state         (T, 8) float32 (layout: Observation::robot_state)
//       obs/grounding           (T, 8) float32 grounding_labels of the state (layout: sim/grounding.h;
//                               the VLM stage's targets; files written before it have none)
//       actions                 (T, 4) float32 in [-1, 1]
//       rewards                 (T) float32, 1 at the final (successful) step
//       dones                   (T) int64, 1 at the final step
//
// obs[t] is the observation before actions[t]. Only successful episodes are
// kept. A takeover file (DemoCollectConfig::lead) holds the expert's part of episodes
// another controller started: obs[0] is the state at the handover, not a reset. Crash safety: each episode is simulated in memory while the file is
// closed, then written as one group whose "complete" attribute is set last,
// and the file is closed (flushed) again; a killed run loses at most the
// episode in flight, and resume deletes a group without the marker.
#pragma once

#include <cstdint>
#include <functional>
#include <map>
#include <string>
#include <vector>

#include "guard/sim/env.h"
#include "guard/sim/expert.h"

namespace guard::sim {

// What collect_demos does. Defaults: nominal 64x64 demonstrations.
struct DemoCollectConfig {
  std::string suite = "tabletop";   // "tabletop" or "tabletop-goal"; every task must belong to it
  std::vector<std::string> tasks;   // task ids (see resolve_task_list)
  int episodes_per_task = 10;       // successful episodes to keep per task, >= 1
  // Tasks that keep another number of episodes than episodes_per_task (task id -> count, >= 1;
  // every id must be in `tasks`). Attempt seeds do not depend on the counts, so a task's first
  // n demos are the same whatever its count.
  std::map<std::string, int> episodes_for;
  std::string out_path;             // the HDF5 file
  bool resume = false;              // continue an existing file (otherwise it must not exist)
  std::uint64_t seed = 0;           // attempt k of task index t uses seed + 100000 * t + k
  EnvConfig env;                    // image size and variation (task_id is set per task)
  int gzip_level = 4;               // deflate level of the image datasets, 0..9 (-1: none)
  std::string video_dir;            // if set, PNG frames and a contact sheet of some episodes go here
  int video_episodes = 1;           // episodes per task written to video_dir
  // A reader holding the file (h5py, another guard command) when a demo is to be written: the
  // writer waits for it, retrying every 0.5 s, up to this long; then the collection stops with
  // an error naming the file (the demos written so far are kept; --resume continues).
  double busy_wait_s = 600;
  // Takeover demonstrations (run_takeover_episode): when set, every attempt starts with this
  // lead and only the expert's part from the handover is recorded. A task then stops at its
  // attempt limit (lead_attempts) without an error: where the lead often finishes the task
  // itself, fewer of its attempts are handed over. `lead_json` (a JSON object naming what drove
  // the lead) goes to /data's attribute "lead", and a resume must give the same.
  EpisodeLead lead;
  std::string lead_json;

  // Lists every problem; empty when valid.
  std::vector<std::string> problems() const;
  // Throws SimError naming every problem.
  void validate() const;
  // Successful episodes to keep for one task.
  int episodes_of(const std::string& task_id) const {
    const auto it = episodes_for.find(task_id);
    return it == episodes_for.end() ? episodes_per_task : it->second;
  }
  // Attempts allowed for one task before giving up: 2 * its episodes + 10 (takeover: 4 * + 20).
  int max_attempts(const std::string& task_id) const {
    return lead ? 4 * episodes_of(task_id) + 20 : 2 * episodes_of(task_id) + 10;
  }
};

// Progress of a collection (passed to the callback after every attempt).
struct DemoProgress {
  std::string task_id;
  int task_demos = 0, task_target = 0;    // kept demos of this task / wanted
  int task_attempts = 0;                  // attempts of this task so far (this run and earlier ones)
  int total_demos = 0, total_target = 0;  // over all tasks
  double elapsed_s = 0;                   // wall time of this run
  bool last_success = false;              // outcome of the latest attempt
};

// Per-task outcome.
struct TaskDemoStats {
  std::string task_id;
  int demos = 0;     // kept (successful) episodes in the file
  int attempts = 0;  // expert episodes run for them (this run and earlier ones)
  int lead_ended = 0;  // takeover: attempts of this run that ended before the handover
  // Success rate of the expert, demos / attempts (0 when no attempt).
  double success_rate() const { return attempts ? static_cast<double>(demos) / attempts : 0.0; }
};

// Outcome of collect_demos.
struct DemoCollectResult {
  std::vector<TaskDemoStats> tasks;
  int written = 0;             // demos written by this run
  int removed_incomplete = 0;  // groups without the commit marker deleted on resume
};

// Runs the scripted experts and appends their successful episodes to
// cfg.out_path. Throws SimError / guard::io::Hdf5Error with the file and the
// problem (existing file without resume, config mismatch on resume, ...).
DemoCollectResult collect_demos(const DemoCollectConfig& cfg,
                                const std::function<void(const DemoProgress&)>& progress = {});

// One demonstration read back.
struct DemoEpisode {
  std::string name;         // "demo_3"
  std::string task_id, instruction, env_config;
  std::uint64_t seed = 0;
  std::int64_t attempt = 0;
  int steps = 0, height = 0, width = 0;
  std::vector<std::uint8_t> agentview_rgb;    // (T, H, W, 3)
  std::vector<std::uint8_t> eye_in_hand_rgb;  // (T, H, W, 3)
  std::vector<float> robot_state;             // (T, 8)
  std::vector<float> actions;                 // (T, 4)
  std::vector<float> rewards;                 // (T)
  std::vector<std::int64_t> dones;            // (T)
};

// Names of the complete demos of a file, sorted by their number.
std::vector<std::string> list_demos(const std::string& path);
// Reads one demo; throws naming the file, the dataset and what was expected.
DemoEpisode read_demo(const std::string& path, const std::string& name);
// The task id of one demo, from its attributes only (no frames read).
std::string read_demo_task_id(const std::string& path, const std::string& name);

}  // namespace guard::sim
