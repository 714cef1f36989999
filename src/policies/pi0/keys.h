// Internal: Pi0's canonical LeRobot key prefixes (with the leading "model.").
#pragma once

#include <string>

namespace guard {
namespace pi0 {
namespace keys {

inline const std::string kPaligemma = "model.paligemma_with_expert.paligemma.";
inline const std::string kVision = kPaligemma + "model.vision_tower.vision_model.";
inline const std::string kProjector = kPaligemma + "model.multi_modal_projector.linear.";
inline const std::string kText = kPaligemma + "model.language_model.";
inline const std::string kLmHead = kPaligemma + "lm_head.weight";
inline const std::string kEmbedTokens = kText + "embed_tokens.weight";
inline const std::string kExpert = "model.paligemma_with_expert.gemma_expert.model.";
inline const std::string kHeads = "model.";

}  // namespace keys
}  // namespace pi0
}  // namespace guard
