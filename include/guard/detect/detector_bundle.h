// A deployable GUARD detector: the fitted Detector plus everything an online
// monitor must reproduce to see the streams it was fitted on (the probe
// settings, the policy, the actions per chunk), saved as one folder
// (`guard fit-detector --out DIR`):
//
//   DIR/guard.json            format "guard-detector-bundle", version, probe settings,
//                             policy identity, n_action_steps, gripper mode, free-form info (data,
//                             splits, search, held-out scores)
//   DIR/detector.json         the Detector (classifier, window, layout, normaliser, band)
//   DIR/detector.safetensors  the classifier's weights (F32)
//   DIR/model_card.md         the same information for a reader
//
// Loading checks the version and every file; each error is one line naming the
// file and field.
#pragma once

#include <string>
#include <vector>

#include "guard/detect/detector.h"
#include "guard/probe/config.h"

namespace guard {

// Format version of a detector folder.
inline constexpr int kDetectorBundleVersion = 1;

struct DetectorBundle {
  Detector detector;            // fixed after fitting
  ProbeConfig probe;            // the monitored stream's probe settings (rho, selection, calibration window, ...)
  std::string policy_identity;  // LoopPolicy::identity() of the policy the streams came from ("" unknown)
  int n_action_steps = 0;       // actions executed per chunk in those streams (0 unknown)
  std::string info_json = "{}"; // provenance and held-out scores (a JSON object, saved as is)
  std::string digest;           // set by load: FNV-1a of the folder's three files (a run fingerprint names it)
  // How those streams executed the grip ("continuous" / "binary", GripperMode in
  // rollout/loop_policy.h; "" unknown: a bundle or rollout file older than the field).
  std::string gripper;

  // The differences between this bundle's probe settings and `other`, one
  // "name (detector X, this run Y)" each; empty when they agree.
  std::vector<std::string> probe_differences(const ProbeConfig& other) const;
};

// "name (detector X, this run Y)" for every probe setting where `detector` and `run` differ.
std::vector<std::string> probe_differences(const ProbeConfig& detector, const ProbeConfig& run);

// Writes the folder (created if needed); model_card: the markdown of model_card.md.
// Throws naming the file that cannot be written.
void save_detector_bundle(const DetectorBundle& bundle, const std::string& dir, const std::string& model_card);

// Reads a folder written by save_detector_bundle; a missing file, another
// format or version, or a bad field is a one-line std::runtime_error naming it.
DetectorBundle load_detector_bundle(const std::string& dir);

// Probe settings as JSON text and back (every field; unknown or ill-typed fields throw naming `where`).
std::string probe_config_to_json(const ProbeConfig& config);
ProbeConfig probe_config_from_json(const std::string& json, const std::string& where);

}  // namespace guard
