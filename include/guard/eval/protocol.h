// The comparison protocol (paper section 4 and appendix "Evaluation
// Benchmarks"): on every task-held-out split each method is fitted on train,
// its hyper-parameters chosen by eval-seen ROC-AUC, its online threshold
// calibrated on the eval-seen successes, and the chosen run reported on
// eval-seen and eval-unseen. GUARD's variants (Table 2, the embedding
// target, leave-one-feature-out) reuse GUARD's chosen configuration of the
// split and change only the stream.
#pragma once

#include <cstddef>
#include <functional>
#include <nlohmann/json.hpp>
#include <string>
#include <vector>

#include "guard/detect/search.h"
#include "guard/eval/rollout_dataset.h"
#include "guard/eval/splits.h"

namespace guard::eval {

struct EvalConfig {
  SplitConfig splits;
  std::vector<std::string> methods;        // make_scorer names; empty = every method, GUARD included
  std::size_t budget = 6;                  // configurations tried per baseline (strided subset of its grid)
  // Keys merged into every grid point of a method, e.g. {"safe_lstm": {"epochs": 100}}
  // to cap training for a budget (recorded in results.json).
  nlohmann::json overrides = nlohmann::json::object();
  SearchSpace guard_space = SearchSpace::paper_manipulation({{3, 8}, {4, 8}, {5, 8}, {6, 8}});
  std::size_t guard_budget = 6;            // GUARD configurations tried (seeded subset of guard_space)
  TrainConfig guard_train;                 // GUARD settings not searched (epochs, patience, ...)
  std::vector<double> alphas = {0.05, 0.10};                       // reported conformal levels
  std::vector<double> alpha_sweep = {0.01, 0.02, 0.05, 0.1, 0.15, 0.2, 0.3, 0.4, 0.5};
  bool table2 = true;                      // rho / selection-mode variants
  bool embedding_target = true;            // token-embedding saliency target
  bool leave_one_out = true;               // retrain without each of the 7 features
  std::function<void(const std::string&)> log;  // progress lines (may be empty)

  // Every problem (unknown method, empty lists, alphas outside (0, 1)).
  std::vector<std::string> problems() const;
  // Caps training for a short run (GUARD 20 epochs, SAFE 100, LogpZO 50, FIPER 30 with
  // networks of width 256/64); the caps land in results.json under protocol.overrides.
  void use_quick_budget();
};

// Runs everything; returns results.json's content (every number, the chosen
// configurations, the split composition, seeds, per-task success).
nlohmann::json run_protocol(const RolloutDataset& data, const EvalConfig& config);

}  // namespace guard::eval
