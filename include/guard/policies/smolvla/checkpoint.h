// SmolVLA checkpoints in the LeRobot folder layout:
//   config.json                       draccus config ("type": "smolvla", features, chunk_size, ...)
//   model.safetensors                 weights under their LeRobot keys (with or without "model.")
//   policy_preprocessor.json          steps; "normalizer_processor" names its state file
//   policy_postprocessor.json         steps; "unnormalizer_processor" names its state file
//   <state files>.safetensors         flat "<feature>.<stat>" statistics
// Architecture dimensions are read from the tensor shapes (plus the optional
// "guard.*" metadata entries of model.safetensors for head counts and norm
// epsilons; absent in LeRobot's files, where SmolVLM2's values are assumed).
#pragma once

#include <map>
#include <memory>
#include <string>
#include <vector>

#include "guard/policies/smolvla/checkpoint_config.h"
#include "guard/policies/smolvla/policy.h"

namespace guard {
namespace smolvla {

// What load_smolvla found besides the weights it used.
struct LoadReport {
  std::vector<std::string> unused_keys;          // tensors in the file the model does not use
  std::map<std::string, std::int64_t> dtype_counts;  // stored dtype -> number of tensors
  std::int64_t n_tensors = 0;                    // tensors in model.safetensors
};

// read_smolvla_config(dir) and read_normalizer_stats(dir, config), the
// torch-free parsing of the folder, are in checkpoint_config.h.

// Loads a whole checkpoint folder. A missing or mis-shaped tensor is an error
// naming the key, the expected and the found shape.
std::unique_ptr<SmolVLA> load_smolvla(const std::string& dir, LoadReport* report = nullptr);

// Copies named tensors into the policy's parameters (keys with or without the
// leading "model."); throws on a missing or mis-shaped key; returns the unused keys.
std::vector<std::string> load_parameters(SmolVLA& policy, const std::map<std::string, at::Tensor>& tensors);

// How save_smolvla stores the weights.
struct SaveOptions {
  // true: LeRobot's mix (VLM and expert layer weights BF16; the expert's
  // cross-attention k/v_proj and the model.* heads F32); false: all F32.
  bool lerobot_dtypes = false;
  // The text of a tokenizer.json to ship: written to DIR/tokenizer/tokenizer.json
  // and named "tokenizer" by the preprocessor's tokenizer step. Empty: the step
  // names the VLM's hub repo (kSmolVlmName), as LeRobot's own folders do.
  std::string tokenizer_json;
};

// Writes the policy as a LeRobot checkpoint folder (created if needed):
// config.json (cameras in the policy's order), model.safetensors, and LeRobot's
// SmolVLA processor pipelines (policy_preprocessor.json: rename, to_batch,
// smolvla_new_line, tokenizer, device, normalizer; policy_postprocessor.json:
// unnormalizer, device) with their normaliser state files.
void save_smolvla(const SmolVLA& policy, const std::string& dir, const SaveOptions& options = {});

}  // namespace smolvla
}  // namespace guard
