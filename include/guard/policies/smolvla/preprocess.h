// SmolVLA's image preprocessing: aspect-preserving bilinear resize into a
// square (LeRobot resize_with_pad: ratio = max(w / S, h / S), new size
// int(h / ratio) x int(w / ratio)), zero padding on the left and top, then
// x * 2 - 1 (so padding becomes -1). Missing cameras are all -1.
#pragma once

#include <ATen/core/Tensor.h>

#include <cstdint>
#include <vector>

#include "guard/policies/smolvla/tokenizer.h"

namespace guard {
namespace smolvla {

// images (B, 3, h, w) float in [0, 1] -> (B, 3, side, side) in [-1, 1].
at::Tensor preprocess_images(const at::Tensor& images, std::int64_t side);
// uint8 HWC frames (B, h, w, 3) in 0..255 -> (B, 3, side, side) in [-1, 1].
at::Tensor preprocess_frames_u8(const at::Tensor& frames, std::int64_t side);
// The image of a missing camera: (B, 3, side, side) of -1.
at::Tensor missing_camera(std::int64_t batch, std::int64_t side);

// SmolVLA's language input for a batch sharing one instruction: the tokenised
// text repeated over `batch` rows, ids (batch, L) int64 and mask (batch, L) bool.
struct LanguageTensors {
  at::Tensor tokens, mask;
};
LanguageTensors language_tensors(const TokenizedText& text, std::int64_t batch);
// The same from token ids and their mask (any tokenizer's: Pi0's sentencepiece tokens too).
LanguageTensors language_tensors(const std::vector<std::int64_t>& ids, const std::vector<bool>& mask, std::int64_t batch);

}  // namespace smolvla
}  // namespace guard
