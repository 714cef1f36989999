// Hyper-parameter search over the paper's spaces (appendix "Hyperparameter
// Search"): a seeded random or grid subset of the product space within a budget,
// each trial trained on the training split and scored by ROC-AUC of the episode
// score Q on the selection split; every trial is logged as one JSON line.
#pragma once

#include <cstddef>
#include <cstdint>
#include <string>
#include <utility>
#include <vector>

#include "guard/detect/classifier.h"
#include "guard/detect/feature_layout.h"
#include "guard/detect/training.h"

namespace guard {

// The product space searched (every list must be non-empty).
struct SearchSpace {
  std::vector<ClassifierType> models;        // backbones
  std::vector<int> hidden;                   // hidden widths
  std::vector<int> layers;                   // recurrent / encoder layers
  std::vector<int> heads;                    // Transformer heads (recurrent models use the first)
  std::vector<int> ff_dim;                   // Transformer feed-forward widths (recurrent: first)
  std::vector<double> dropout;               // dropout rates
  std::vector<double> lr;                    // learning rates
  std::vector<double> weight_decay;          // AdamW weight decays
  std::vector<int> batch_size;               // mini-batch sizes
  std::vector<double> grad_clip;             // clipping norms (0 = off)
  std::vector<std::pair<int, int>> windows;  // (w, n) window configurations

  // Table "shared model and training search space" (manipulation benchmarks) with the given windows.
  static SearchSpace paper_manipulation(std::vector<std::pair<int, int>> windows);
  // Table "Alpamayo" (Transformer only, w in {3,5}, n in {2..5}).
  static SearchSpace paper_alpamayo();
  // LIBERO windows {(20,8)}.
  static std::vector<std::pair<int, int>> windows_libero();
  // SimplerEnv windows {(3,16),(5,12),(8,8),(10,8),(12,6),(15,6),(18,5),(20,4),(20,8)}.
  static std::vector<std::pair<int, int>> windows_simpler();
  // Meta-World windows {3,4,5,6} x {4,8,16,32,64}.
  static std::vector<std::pair<int, int>> windows_metaworld();

  // Number of points of the product space.
  std::size_t size() const;
  // Every problem (an empty list, invalid values).
  std::vector<std::string> problems() const;
};

// One point of the space, as the configurations it trains with.
struct SearchTrial {
  std::size_t index = 0;        // flat index in the product space
  ClassifierConfig model;       // architecture
  TrainConfig train;            // optimisation and windows
};

// How the search runs.
struct SearchConfig {
  bool grid = false;        // true: an evenly strided subset of the grid in order; false: seeded random subset
  std::size_t budget = 20;  // trials at most (the whole space when larger)
  uint64_t seed = 0;        // random subset and per-trial training seeds
  std::string log_path;     // JSON-lines log (one object per trial; appended); empty = none
  TrainConfig base;         // settings not searched (epochs, patience, val split, targets, short rule)
  int n_features = 7;       // F of the feature stream
};

// Result of one trial.
struct TrialResult {
  SearchTrial trial;         // what was trained
  double eval_auc = 0.0;     // ROC-AUC of Q on the selection split (NaN on error)
  double best_val_loss = 0;  // validation loss at the kept epoch (NaN without validation)
  int epochs = 0;            // epochs run
  double seconds = 0.0;      // training + scoring time
  std::size_t n_no_lse_failures = 0;  // training failures without an LSE (targets.no_lse applied)
  std::size_t n_short_episodes = 0;   // training episodes shorter than the window
  std::string error;         // non-empty when the trial failed (it is skipped, not fatal)
};

// All trials and the best one.
struct SearchResult {
  std::vector<TrialResult> trials;  // in run order
  long best = -1;                   // index into trials of the highest eval AUC (-1: all failed)
};

// The point with flat index i (mixed radix over the lists, windows slowest).
SearchTrial search_trial(const SearchSpace& space, std::size_t i, const SearchConfig& cfg);

// The flat indices the search visits (grid: strided; random: distinct, seeded).
std::vector<std::size_t> search_indices(const SearchSpace& space, const SearchConfig& cfg);

// Runs the search on the (T, F) stream `stream`: trains on train_indices, selects on eval_indices
// (both classes needed).
SearchResult hyperparameter_search(const RolloutSet& set, const std::vector<std::size_t>& train_indices,
                                   const std::vector<std::size_t>& eval_indices, const std::string& stream,
                                   const SearchSpace& space, const SearchConfig& cfg);

}  // namespace guard
