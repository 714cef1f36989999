// A detector to deploy (`guard fit-detector`): the protocol's GUARD search and
// fit on all (or the named) tasks of a rollout file, with a held-out part of
// every (task, outcome) stratum to report what the chosen detector reaches.
//   train      (EvalConfig::splits.train_fraction)      fits every candidate
//   selection  (splits.selection_fraction)              chooses the candidate (within-task
//                                                       ROC-AUC on the task-min horizon) and
//                                                       calibrates the conformal band on its successes
//   held-out   (the rest)                               reported in the model card only
// The bundle carries the probe settings, policy identity and actions per chunk
// of the file's run fingerprint, so an online monitor can refuse streams of
// another kind.
#pragma once

#include <memory>
#include <string>
#include <vector>

#include "guard/detect/detector_bundle.h"
#include "guard/eval/protocol.h"

namespace guard::eval {

struct DeployOptions {
  std::vector<std::string> tasks;  // task names to fit on (empty: every task of the file)
  double alpha = 0.1;              // the alarm's miscoverage level
  std::string source;              // the rollout file's path (recorded; named in errors)
};

struct DeployResult {
  std::unique_ptr<DetectorBundle> bundle;
  std::string model_card;          // markdown
  std::string card_json;           // the same as JSON (also the bundle's info)
};

// Fits the detector; throws naming the file when it has no run fingerprint,
// a named task is not in it, or a part of the split lacks both outcomes.
DeployResult fit_deployable_detector(const RolloutDataset& data, const EvalConfig& config, const DeployOptions& options);

}  // namespace guard::eval
