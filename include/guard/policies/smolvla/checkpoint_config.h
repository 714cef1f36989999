// The torch-free half of the LeRobot checkpoint-folder reader (checkpoint.h has
// the whole loader): config.json with the model.safetensors header and metadata,
// and the normaliser statistics of the processor files
//   policy_preprocessor.json          steps; "normalizer_processor" names its state file
//   policy_postprocessor.json         steps; "unnormalizer_processor" names its state file
//   <state files>.safetensors         flat "<feature>.<stat>" statistics
//   tokenizer/tokenizer.json          (or tokenizer.json) the tokenizer, when shipped
// config.json is read as LeRobot reads it: the cameras in the file's order
// (camera block c of the prefix is the c-th VISUAL input feature), and the
// LeRobot settings this implementation does not implement are refused by name
// (add_image_special_tokens, adapt_to_pi_aloha, use_delta_joint_actions_aloha
// true; resize_imgs_with_padding other than the image side; vlm_model_name
// other than kSmolVlmName; empty_cameras > 0; attention_mode other than
// "cross_attn"). None of these functions includes or calls libtorch (the fuzz target
// fuzz/fuzz_lerobot_config.cpp builds them on their own). Both throw
// std::runtime_error (io::SafetensorsError for a broken safetensors file, a
// subclass) with one line naming the file and field on bad input.
#pragma once

#include <string>

#include "guard/policies/smolvla/config.h"

namespace guard {
namespace smolvla {

// The VLM this SmolVLA implementation follows (LeRobot's vlm_model_name
// default); config.json may name no other.
inline constexpr const char* kSmolVlmName = "HuggingFaceTB/SmolVLM2-500M-Video-Instruct";

// The config of a checkpoint folder (config.json + model.safetensors header);
// throws std::runtime_error naming the file and field on bad input. An accepted
// config has no problems().
SmolVLAConfig read_smolvla_config(const std::string& dir);

// The normaliser statistics of a checkpoint folder: the "normalizer_processor"
// step of policy_preprocessor.json and the "unnormalizer_processor" step of
// policy_postprocessor.json with their state files (the preprocessor's eps; on
// a feature in both, the preprocessor's statistics). A missing processor file
// contributes nothing, but every feature that config.json's
// normalization_mapping declares normalised (config's state and action) must
// come out with that mode and statistics of its dimension. Throws
// std::runtime_error naming the file and field; the result has no problems().
NormalizerStats read_normalizer_stats(const std::string& dir, const SmolVLAConfig& config);

// The tokenizer.json of a checkpoint folder, first found of
//   DIR/<tokenizer_name>/tokenizer.json   when policy_preprocessor.json's
//                                         "tokenizer_processor" step names a
//                                         folder inside DIR (newer LeRobot:
//                                         tokenizer_name "tokenizer")
//   DIR/tokenizer.json                    (what guard train-policy writes)
//   DIR/tokenizer/tokenizer.json
// Throws std::runtime_error, one line, when there is none: it names the folder,
// what was looked for, and the hub repo the folder names instead (older
// folders such as lerobot/smolvla_base ship no tokenizer: tokenizer_name, or
// config.json's vlm_model_name, is a Hugging Face repo).
std::string find_tokenizer_file(const std::string& dir);

}  // namespace smolvla
}  // namespace guard
