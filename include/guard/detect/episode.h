// Episodes of per-step feature vectors and sets of them (paper section 3.6,
// appendix "Functional Conformal Prediction"): the data every detector in GUARD
// (the temporal classifier and the baselines) is trained and evaluated on.
#pragma once

#include <cstddef>
#include <cstdint>
#include <string>
#include <utility>
#include <vector>

namespace guard {

// Where the GUARD-specific flags live inside a feature vector. GUARD's stream is
// x_t = [S, B, E, G, theta, c, b]; other streams (baselines) may have neither.
struct FeatureLayout {
  int calibration_index = 5;  // index of c_t (calibration active), -1 = none
  int lse_index = 6;          // index of b_t (low-sensitivity event), -1 = none

  // Every problem with this layout for streams of n_features features (empty = valid).
  std::vector<std::string> problems(int n_features) const;
};

// One rollout: T steps of F features, its success/failure label, task and calibration flags.
struct Episode {
  std::string id;               // unique name inside a set (the HDF5 group name)
  int task_id = 0;              // task index (for seen/unseen splits)
  bool failed = false;          // trajectory label y_i: true = failure (the positive class)
  int n_features = 0;           // F
  std::vector<float> x;         // (T, F) row-major features x_{0:T-1}
  std::vector<uint8_t> calib;   // (T,) calibration flags c_t in {0,1}
  std::vector<uint8_t> lse;     // (T,) low-sensitivity events b_t when x has no b_t column (targets); may be empty

  // Number of steps T.
  std::size_t length() const { return n_features > 0 ? x.size() / static_cast<std::size_t>(n_features) : 0; }
  // Feature f of step t.
  float at(std::size_t t, int f) const { return x[t * static_cast<std::size_t>(n_features) + static_cast<std::size_t>(f)]; }
  // Pointer to the F features of step t.
  const float* step(std::size_t t) const { return x.data() + t * static_cast<std::size_t>(n_features); }
  // Every problem (sizes, flags not 0/1, non-finite values), each naming this episode and the field.
  std::vector<std::string> problems() const;
};

// First post-calibration step t^0 = 1 + max{t : c_t = 1}, 0 when no step is flagged
// (appendix eq. for t_i^0). May equal length() when calibration lasts to the end.
std::size_t post_calibration_start(const Episode& ep);
// The same from the flags alone (a rollout's calib before it becomes an Episode).
std::size_t post_calibration_start(const std::vector<uint8_t>& calib);

// Sets calib from feature column `index` (c_t = 1 where the value > 0.5).
void calibration_from_feature(Episode& ep, int index);

// An ordered collection of episodes with the same feature dimension.
struct EpisodeSet {
  std::vector<std::string> feature_names;  // (F,) names, may be empty
  std::vector<Episode> episodes;            // in file order

  // Number of episodes.
  std::size_t size() const { return episodes.size(); }
  // F, taken from the first episode (0 when empty).
  int n_features() const { return episodes.empty() ? static_cast<int>(feature_names.size()) : episodes.front().n_features; }
  // Every problem in the set (dimension mismatches, duplicate ids, per-episode problems).
  std::vector<std::string> problems() const;
  // Throws std::invalid_argument listing every problem (prefixed by `what`).
  void validate(const std::string& what = "episode set") const;
  // The sub-set with the given indices (in that order).
  EpisodeSet subset(const std::vector<std::size_t>& indices) const;
  // Indices of episodes whose task id is in `tasks`.
  std::vector<std::size_t> indices_of_tasks(const std::vector<int>& tasks) const;
  // Trajectory labels (1 = failure) in episode order.
  std::vector<int> labels() const;
};

// Splits `indices` into (first, second) with `second_fraction` of each label in the
// second part (stratified, seeded; at least one of each label on each side when possible).
std::pair<std::vector<std::size_t>, std::vector<std::size_t>> stratified_split(
    const EpisodeSet& set, const std::vector<std::size_t>& indices, double second_fraction, uint64_t seed);

}  // namespace guard
