#include "guard/policies/pi0/preprocess.h"

#include <torch/torch.h>

#include <algorithm>
#include <sstream>
#include <stdexcept>
#include <vector>

namespace guard {
namespace pi0 {

ResizedSize resized_size(std::int64_t h, std::int64_t w, std::int64_t side) {
  if (h < 1 || w < 1 || side < 1)
    throw std::invalid_argument("pi0 preprocess: frame " + std::to_string(h) + " x " + std::to_string(w) + " into side " +
                                std::to_string(side) + " (expected positive sizes)");
  // as openpi / LeRobot compute it, in double precision: int(h / ratio), int(w / ratio)
  const double ratio = std::max(static_cast<double>(w) / side, static_cast<double>(h) / side);
  ResizedSize r;
  r.height = std::max<std::int64_t>(1, static_cast<std::int64_t>(h / ratio));
  r.width = std::max<std::int64_t>(1, static_cast<std::int64_t>(w / ratio));
  return r;
}

at::Tensor preprocess_images(const at::Tensor& images, std::int64_t side) {
  if (!images.defined() || images.dim() != 4 || images.size(1) != 3) {
    std::ostringstream os;
    os << "pi0 preprocess: images have shape " << (images.defined() ? images.sizes() : at::IntArrayRef{})
       << ", expected [B, 3, h, w] float in [0, 1]";
    throw std::invalid_argument(os.str());
  }
  const auto h = images.size(2), w = images.size(3);
  auto x = images.to(torch::kFloat) * 2.0 - 1.0;  // (B, 3, h, w) in [-1, 1]
  if (h == side && w == side) return x;
  const ResizedSize r = resized_size(h, w, side);
  namespace F = torch::nn::functional;
  if (r.height != h || r.width != w)
    x = F::interpolate(x, F::InterpolateFuncOptions()
                              .size(std::vector<std::int64_t>{r.height, r.width})
                              .mode(torch::kBilinear)
                              .align_corners(false))
            .clamp(-1.0, 1.0);
  const std::int64_t pad_h = std::max<std::int64_t>(0, side - r.height), pad_w = std::max<std::int64_t>(0, side - r.width);
  const std::int64_t top = pad_h / 2, left = pad_w / 2;
  return torch::constant_pad_nd(x, {left, pad_w - left, top, pad_h - top}, kImagePadValue);  // (B, 3, side, side)
}

at::Tensor preprocess_frames_u8(const at::Tensor& frames, std::int64_t side) {
  if (!frames.defined() || frames.dim() != 4 || frames.size(3) != 3) {
    std::ostringstream os;
    os << "pi0 preprocess: frames have shape " << (frames.defined() ? frames.sizes() : at::IntArrayRef{})
       << ", expected [B, h, w, 3] uint8";
    throw std::invalid_argument(os.str());
  }
  return preprocess_images(frames.permute({0, 3, 1, 2}).to(torch::kFloat) / 255.0, side);
}

}  // namespace pi0
}  // namespace guard
