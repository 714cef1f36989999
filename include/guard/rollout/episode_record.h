// One monitored rollout in memory, and its HDF5 group (layout in
// docs/rollout.md). Everything a detector or figure needs is here: GUARD's
// 7-vector for every probe variant, the raw probe outputs, the baselines'
// inputs, labels and timings. T = chunk-generation steps of the episode.
#pragma once

#include <cstdint>
#include <string>
#include <vector>

#include "guard/io/hdf5.h"
#include "guard/probe/warnings.h"

namespace guard::rollout {

// One probe variant's stream.
struct VariantStream {
  std::string name;
  std::vector<double> features;                // (T, 7) [S, B, E, G, theta, c, b]
  std::vector<double> norms;                   // (T, 4) ||r+||, ||r+ - r^-vis||, ||r+ - r^-lang||, ||r+ - r^-both||
  std::vector<std::int32_t> selected_visual;   // (T, k_vis) ablated visual positions, rank order
  std::vector<std::int32_t> selected_language; // (T, k_lang)
  std::vector<std::uint8_t> ok;                // (T) 0 where the probe met non-finite values
  int k_vis = 0, k_lang = 0;
  ProbeWarnings warnings;
};

// Stage timings of one chunk step, milliseconds.
enum TimingColumn : int { kTimeSim = 0, kTimeEncode, kTimeSample, kTimeProbe, kTimeBaselines, kNumTimings };
// Column names of the timing dataset.
extern const char* const kTimingNames[kNumTimings];

struct EpisodeRecord {
  int global_index = 0;             // position in the full collection (tasks x episodes)
  std::string task_name;            // task id string
  int task_id = 0;                  // task index in the registry
  std::string instruction;
  std::uint64_t seed = 0;
  bool success = false;
  int length = 0;                   // control steps executed
  int n_chunks = 0;                 // T
  int n_action_steps = 0;           // actions executed per chunk (STAC's execution horizon k)

  int n_positions = 0;                          // N cache positions
  std::vector<std::uint8_t> kinds;              // (N) TokenKind values
  std::vector<float> saliency;                  // (T, N) KV-cache saliency g_i
  std::vector<float> embedding_saliency;        // (T, N) token-embedding saliency, empty if not recorded
  std::vector<VariantStream> variants;

  int embed_dim = 0, flow_steps = 0, expert_width = 0;
  std::vector<float> prefix_embedding;          // (T, E) pooled prefix hidden state
  std::vector<float> pre_velocity;              // (T, K, W) expert pre-velocity, mean over the chunk, per flow step
  int n_samples = 0, horizon = 0;
  std::vector<float> sampled_chunks;            // (T, B, H, 4) extra chunks (simulator actions), independent noise
  std::vector<float> sampled_ee;                // (T, B, H, 3) their commanded end-effector positions
  std::vector<float> executed_chunk;            // (T, H, 4) the chunk the policy produced (simulator actions)
  std::vector<float> tcp;                       // (T, 3) end-effector position at each chunk step
  int image_size = 0;
  std::vector<std::uint8_t> agentview_rgb;      // (T, S, S, 3) optional
  std::vector<std::uint8_t> eye_in_hand_rgb;    // (T, S, S, 3) optional
  std::vector<double> timing_ms;                // (T, kNumTimings)
  // online monitor (guard rollout --detector), empty without one
  std::vector<double> monitor_q;                // (T) score q_t
  std::vector<double> monitor_tau;              // (T) band tau_t (NaN while calibrating)
  std::vector<std::uint8_t> monitor_alarm;      // (T) 1 where q_t > tau_t
  bool stopped_on_alarm = false;                // the episode ended at its first alarm (--stop-on-alarm)
  std::int64_t sim_nonfinite_actions = 0, sim_physics_warnings = 0;

  // Every inconsistency between the sizes above (empty when consistent).
  std::vector<std::string> problems() const;
};

// Group name of an episode: "ep_<global index, 5 digits>".
std::string episode_group_name(int global_index);

// Writes the record as a new group under data, crash-consistently
// (io::append_record: visible only once complete).
void write_episode(io::Hdf5Group& data, const EpisodeRecord& record);
// What read_episode reads (everything by default).
struct EpisodeReadOptions {
  bool baselines = true;  // the baselines' inputs (prefix embedding, pre-velocity, samples, executed chunk); tcp always
  bool frames = true;     // obs/* camera frames
};

// Reads a complete episode group back; throws io::Hdf5Error naming the field.
EpisodeRecord read_episode(const io::Hdf5Group& group, const EpisodeReadOptions& options = {});

}  // namespace guard::rollout
