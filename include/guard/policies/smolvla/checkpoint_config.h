// The torch-free half of the LeRobot checkpoint-folder reader (checkpoint.h has
// the whole loader): config.json with the model.safetensors header and metadata,
// and the normaliser statistics of the processor files
//   policy_preprocessor.json          steps; "normalizer_processor" names its state file
//   policy_postprocessor.json         steps; "unnormalizer_processor" names its state file
//   <state files>.safetensors         flat "<feature>.<stat>" statistics
// Neither function includes or calls libtorch (the fuzz target
// fuzz/fuzz_lerobot_config.cpp builds them on their own). Both throw
// std::runtime_error (io::SafetensorsError for a broken safetensors file, a
// subclass) with one line naming the file and field on bad input.
#pragma once

#include <string>

#include "guard/policies/smolvla/config.h"

namespace guard {
namespace smolvla {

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

}  // namespace smolvla
}  // namespace guard
