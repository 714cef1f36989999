// Pi0's image preprocessing (openpi's resize_with_pad, as LeRobot's pi0 runs
// it): pixels in [0, 1] map to [-1, 1] (x * 2 - 1), then an aspect-preserving
// bilinear resize (align_corners false, no antialias) to int(h / r) x
// int(w / r) with r = max(w / side, h / side), centred in the side x side
// square: top and left get floor(pad / 2) rows / columns, bottom and right
// the rest, filled with -1 (black). A frame already side x side is left as it
// is. side = the vision tower's input size (config.json's image_resolution /
// resize_imgs_with_padding, checked against the position embedding).
//
// LeRobot's own order (resize in [0, 1], pad with -1, then x * 2 - 1) maps its
// padding to -3; both agree wherever nothing is padded (square frames, as in
// the tabletop suite). SmolVLA pads on the left and top only
// (smolvla/preprocess.h).
#pragma once

#include <ATen/core/Tensor.h>

#include <cstdint>

namespace guard {
namespace pi0 {

// The pad value in the [-1, 1] range: black.
inline constexpr double kImagePadValue = -1.0;

// The resized size (height, width) of an h x w frame inside a side x side square.
struct ResizedSize {
  std::int64_t height = 0, width = 0;
};
ResizedSize resized_size(std::int64_t h, std::int64_t w, std::int64_t side);

// images (B, 3, h, w) float in [0, 1] -> (B, 3, side, side) in [-1, 1];
// throws std::invalid_argument on another shape.
at::Tensor preprocess_images(const at::Tensor& images, std::int64_t side);
// uint8 HWC frames (B, h, w, 3) in 0..255 -> (B, 3, side, side) in [-1, 1].
at::Tensor preprocess_frames_u8(const at::Tensor& frames, std::int64_t side);

}  // namespace pi0
}  // namespace guard
