// Per-step inputs of every failure detector, GUARD's own and the competitors': one
// rollout is a set of named streams, each a (T, ...) array with one row per
// chunk-generation step t, with its label, task and GUARD's calibration flags.
// The rollout file is read into this type (guard/eval/rollout_dataset.h) and every
// scorer reads it as it is: GUARD's detector (guard/detect) reads its (T, F)
// feature matrix from a named stream, the baselines (guard/baselines) theirs.
//
// Stream names and per-step shapes (letters: D embedding width, K flow steps,
// H chunk horizon, W expert width, B sampled chunks, A action dims, F GUARD features):
//   "embedding"       (T, D)        pooled prefix (observation) embedding (960-d for SmolVLA)
//   "pre_velocity"    (T, K, H, W)  action-expert output before the velocity projection, per
//                                   flow step and chunk position; or (T, K, W) when the mean over
//                                   the chunk positions H was taken by the recorder (guard rollout)
//   "action_samples"  (T, B, H, A)  B chunks sampled from the same observation, independent noise
//   "ee_samples"      (T, B, H, 3)  end-effector positions of those B chunks
//   "executed_chunk"  (T, H, A)     the chunk actually sent to the robot
//   "guard"           (T, F)        GUARD's stream [S, B, E, G, theta, c, b] (guard/detect)
// A method reads only the streams it needs (FailureScorer::required_streams()).
// Storage of these streams on disk is the rollout area's job.
#pragma once

#include <cstddef>
#include <cstdint>
#include <map>
#include <string>
#include <utility>
#include <vector>

namespace guard {

// Standard stream names (see the table above).
namespace streams {
inline constexpr const char* kEmbedding = "embedding";
inline constexpr const char* kPreVelocity = "pre_velocity";
inline constexpr const char* kActionSamples = "action_samples";
inline constexpr const char* kEeSamples = "ee_samples";
inline constexpr const char* kExecutedChunk = "executed_chunk";
inline constexpr const char* kGuard = "guard";
}  // namespace streams

// One named stream: T rows of prod(step_shape) floats.
struct FeatureStream {
  std::vector<std::int64_t> step_shape;  // shape of one step, e.g. {D} or {B, H, 3}
  std::vector<float> data;               // (T, prod(step_shape)) row-major

  // prod(step_shape) (0 when step_shape is empty or has a zero).
  std::size_t step_size() const;
  // Number of rows T.
  std::size_t length() const;
  // Pointer to the step_size() values of step t.
  const float* step(std::size_t t) const { return data.data() + t * step_size(); }
};

// One rollout: its label, task and streams (all with the same T).
struct RolloutFeatures {
  std::string id;                                 // unique name inside a set
  int task_id = 0;                                // task index (seen/unseen splits)
  bool failed = false;                            // label: true = failure (positive class)
  std::vector<std::uint8_t> calib;                // (T,) GUARD calibration flags c_t; empty = none
  std::vector<std::uint8_t> lse;                  // (T,) GUARD's low-sensitivity events b_t of the default
                                                  // stream (training targets of a stream without b); empty = none
  std::map<std::string, FeatureStream> streams;  // by name

  // T (of the first stream; 0 without streams).
  std::size_t length() const;
  // True when the stream exists.
  bool has(const std::string& name) const { return streams.count(name) != 0; }
  // The stream `name`; throws std::invalid_argument naming the rollout and the stream when absent.
  const FeatureStream& stream(const std::string& name) const;
  // Every problem (unequal T, data size not a multiple of the step size, non-finite values,
  // calib of the wrong length or not 0/1), each naming the rollout and the stream.
  std::vector<std::string> problems() const;
  // The first n steps of every stream (n clamped to T).
  RolloutFeatures prefix(std::size_t n) const;
};

// An ordered collection of rollouts.
struct RolloutSet {
  std::vector<RolloutFeatures> rollouts;  // in order

  // Number of rollouts.
  std::size_t size() const { return rollouts.size(); }
  // Every problem: per-rollout problems, duplicate ids, a stream whose step shape differs between rollouts.
  std::vector<std::string> problems() const;
  // Throws std::invalid_argument listing every problem (prefixed by `what`).
  void validate(const std::string& what = "rollout set") const;
  // Labels (1 = failure) in order.
  std::vector<int> labels() const;
  // 0..size()-1.
  std::vector<std::size_t> all_indices() const;
  // Indices among `indices` whose label is failed == want_failed.
  std::vector<std::size_t> with_label(const std::vector<std::size_t>& indices, bool want_failed) const;
  // Indices of the rollouts whose task id is in `tasks`.
  std::vector<std::size_t> indices_of_tasks(const std::vector<int>& tasks) const;
  // The sub-set with the given indices (in that order); throws std::out_of_range on a bad index.
  RolloutSet subset(const std::vector<std::size_t>& indices) const;
};

// Splits `indices` into (first, second) with `second_fraction` of each label in the
// second part (stratified, seeded; at least one of each label on each side when possible).
std::pair<std::vector<std::size_t>, std::vector<std::size_t>> stratified_split(
    const RolloutSet& set, const std::vector<std::size_t>& indices, double second_fraction, std::uint64_t seed);

// Throws std::invalid_argument unless every rollout in `indices` has the streams `names`
// with one common step shape; `who` (the method name) prefixes the message.
void require_streams(const RolloutSet& set, const std::vector<std::size_t>& indices,
                     const std::vector<std::string>& names, const std::string& who);

}  // namespace guard
