// Training of the window classifier: from_first_lse targets on (w, n) windows,
// masked BCE, AdamW with weight decay, optional gradient clipping, mini-batches,
// early stopping on a stratified validation split of the training rollouts.
#pragma once

#include <cstddef>
#include <cstdint>
#include <string>
#include <vector>

#include "guard/detect/classifier.h"
#include "guard/detect/feature_layout.h"
#include "guard/detect/normalization.h"
#include "guard/detect/targets.h"
#include "guard/detect/windows.h"

namespace guard {

// Optimisation settings. Defaults follow the paper's search space midpoints.
struct TrainConfig {
  double lr = 1e-3;             // AdamW learning rate
  double weight_decay = 1e-4;   // AdamW decoupled weight decay
  int batch_size = 128;         // windows per mini-batch
  double grad_clip = 0.0;       // max global gradient norm; 0 = clipping off
  int max_epochs = 60;          // upper bound on epochs
  int patience = 8;             // epochs without validation improvement before stopping
  int max_steps = 0;            // optimiser steps cap (0: none); the evaluation's equal budget across methods
  double val_fraction = 0.2;    // share of training rollouts (per label) held out for early stopping; 0 = none
  uint64_t seed = 0;            // seeds initialisation, split, shuffling and dropout
  WindowConfig window;          // (w, n) training windows; w is also the detector's window L
  TargetConfig targets;         // from_first_lse options

  // Every problem with the settings for streams of n_features features.
  std::vector<std::string> problems(int n_features) const;
};

// What training did.
struct TrainHistory {
  std::vector<double> train_loss;   // mean masked BCE per epoch
  std::vector<double> val_loss;     // validation BCE per epoch (empty without validation)
  int best_epoch = -1;              // epoch whose weights were kept (0-based)
  std::size_t optimizer_steps = 0;  // parameter updates over every epoch run
  std::size_t n_train_episodes = 0, n_val_episodes = 0;  // after the split
  std::size_t n_train_windows = 0, n_val_windows = 0;    // sampled windows
  std::size_t n_short_episodes = 0;    // episodes with T < w (handled by window.short_episodes)
  std::size_t n_no_lse_failures = 0;   // failures without LSE (handled by targets.no_lse)
  std::size_t n_excluded = 0;          // episodes left out by the no-LSE rule
  double seconds = 0.0;                // wall time
};

// A trained classifier with the normaliser fitted on its training split.
struct TrainedClassifier {
  Classifier model;              // in eval mode
  FeatureNormalizer normalizer;  // fitted on the training rollouts (not validation)
  TrainHistory history;          // losses and counts
};

// Trains on the (T, F) stream `stream` of the rollouts set.rollouts[train_indices] (in that
// order; each needs the stream, see feature_problems). Initial weights come from cfg.seed,
// dropout masks from the model's own generator seeded with cfg.seed + 1, split and shuffling
// from generators seeded from cfg.seed (never libtorch's global generator while training),
// so the same inputs, seed and thread count give bit-identical weights, in any thread. Throws on an empty split,
// invalid settings, non-finite features, or a window longer than every training rollout.
TrainedClassifier train_classifier(const RolloutSet& set, const std::vector<std::size_t>& train_indices,
                                   const std::string& stream, const ClassifierConfig& model_cfg,
                                   const TrainConfig& cfg);

}  // namespace guard
