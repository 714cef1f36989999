// Pi0 checkpoints in the LeRobot folder layout:
//   config.json                 draccus config ("type": "pi0", input/output features, chunk_size, ...)
//   model.safetensors           weights under LeRobot's keys, with or without the leading "model."
//                               (paligemma_with_expert.paligemma.model.{vision_tower.vision_model, ...,
//                               multi_modal_projector.linear, language_model}, paligemma.lm_head,
//                               paligemma_with_expert.gemma_expert.model, state_proj, action_in_proj,
//                               action_out_proj, action_time_mlp_{in,out} or the older time_mlp_{in,out})
//   policy_{pre,post}processor.json + state files   the normaliser (as for SmolVLA)
//   tokenizer.model (or tokenizer/tokenizer.model)  the sentencepiece model, when shipped
// Dimensions come from the tensor shapes; head counts from the optional
// "guard.*" metadata of model.safetensors (absent in LeRobot's files, where
// the PaliGemma / Gemma 300M values are assumed: SigLIP 16 heads, head dim 256,
// eps 1e-6). A missing embed_tokens table is taken from lm_head.weight (tied).
// Errors are one line naming the file, the key and the shapes.
#pragma once

#include <map>
#include <memory>
#include <string>
#include <vector>

#include "guard/policies/pi0/policy.h"

namespace guard {
namespace pi0 {

// The PaliGemma tokenizer's hub repo (LeRobot's pi0 processor names it).
inline constexpr const char* kPaligemmaTokenizerName = "google/paligemma-3b-pt-224";

// The canonical key of a stored key: the leading "model." added when absent,
// model.time_mlp_{in,out}.* renamed to model.action_time_mlp_{in,out}.*.
std::string canonical_key(const std::string& key);

// The config of a Pi0 folder (config.json + model.safetensors' header), torch-free;
// throws std::runtime_error naming the file and field. The result has no problems().
Pi0Config read_pi0_config(const std::string& dir);

// What load_pi0 found besides the weights it used.
struct Pi0LoadReport {
  std::vector<std::string> unused_keys;             // stored keys the model does not use (canonical)
  std::map<std::string, std::int64_t> dtype_counts;  // stored dtype -> tensors
  std::int64_t n_tensors = 0;
  bool embed_from_lm_head = false;                  // embed_tokens was absent: lm_head.weight used
};

// Copies tensors (stored keys) into the policy; throws std::runtime_error
// naming the key, expected and found shapes; returns the unused keys.
std::vector<std::string> load_pi0_parameters(Pi0& policy, const std::map<std::string, at::Tensor>& tensors,
                                             bool* embed_from_lm_head = nullptr);

// Loads a whole folder (config, weights, normaliser).
std::unique_ptr<Pi0> load_pi0(const std::string& dir, Pi0LoadReport* report = nullptr);

// How save_pi0 writes the weights (the variants LeRobot's files come in).
struct Pi0SaveOptions {
  bool model_prefix = true;           // keys with the leading "model." (false: without)
  bool legacy_time_mlp_names = false; // model.time_mlp_{in,out} instead of action_time_mlp_{in,out}
  bool tied_embedding = false;        // paligemma.lm_head.weight instead of language_model.embed_tokens.weight
  bool bf16 = false;                  // every tensor stored as BF16 (else F32)
  bool guard_metadata = true;         // the guard.* head counts and eps (false: LeRobot's defaults apply)
  std::string tokenizer_model;        // a sentencepiece model file to copy to DIR/tokenizer.model (empty: none)
};

// Writes the policy as a LeRobot pi0 folder (created if needed).
void save_pi0(const Pi0& policy, const std::string& dir, const Pi0SaveOptions& options = {});

// A small random Pi0 checkpoint in the LeRobot layout, for tests: Pi0(config,
// seed) weights and MEAN_STD statistics for state and action drawn from seed
// (means in [-1, 1], stds in [0.5, 2]); returns the policy it wrote.
std::unique_ptr<Pi0> write_random_pi0(const std::string& dir, const Pi0Config& config, std::uint64_t seed,
                                      const Pi0SaveOptions& options = {});

// The sentencepiece model of a folder: DIR/tokenizer.model or DIR/tokenizer/tokenizer.model;
// throws one line naming the folder and the hub repo LeRobot's folders name instead.
std::string find_pi0_tokenizer(const std::string& dir);

}  // namespace pi0
}  // namespace guard
