#include "guard/policies/smolvla/preprocess.h"

#include <torch/torch.h>

#include <algorithm>
#include <sstream>
#include <stdexcept>
#include <string>
#include <vector>

namespace guard {
namespace smolvla {

LanguageTensors language_tensors(const TokenizedText& text, std::int64_t batch) {
  return language_tensors(text.ids, text.mask, batch);
}

LanguageTensors language_tensors(const std::vector<std::int64_t>& ids, const std::vector<bool>& mask, std::int64_t batch) {
  if (ids.size() != mask.size() || batch < 1)
    throw std::invalid_argument("smolvla language_tensors: " + std::to_string(ids.size()) + " ids with " +
                                std::to_string(mask.size()) + " mask entries for batch " + std::to_string(batch) +
                                " (expected equal lengths and a batch >= 1)");
  const auto L = static_cast<std::int64_t>(ids.size());
  std::vector<std::uint8_t> mk(mask.begin(), mask.end());
  LanguageTensors out;
  out.tokens = torch::tensor(ids, torch::kLong).view({1, L}).expand({batch, L}).contiguous();
  out.mask = torch::from_blob(mk.data(), {1, L}, torch::kUInt8).to(torch::kBool).expand({batch, L}).contiguous();
  return out;
}

at::Tensor preprocess_images(const at::Tensor& images, std::int64_t side) {
  if (images.dim() != 4 || images.size(1) != 3) {
    std::ostringstream os;
    os << "smolvla preprocess: images have shape " << images.sizes() << ", expected [B, 3, h, w]";
    throw std::invalid_argument(os.str());
  }
  const auto h = images.size(2), w = images.size(3);
  const double ratio = std::max(static_cast<double>(w) / side, static_cast<double>(h) / side);
  const auto rh = static_cast<std::int64_t>(h / ratio), rw = static_cast<std::int64_t>(w / ratio);
  namespace F = torch::nn::functional;
  auto x = images.to(torch::kFloat);
  if (rh != h || rw != w)
    x = F::interpolate(x, F::InterpolateFuncOptions()
                              .size(std::vector<std::int64_t>{rh, rw})
                              .mode(torch::kBilinear)
                              .align_corners(false));
  x = torch::constant_pad_nd(x, {std::max<std::int64_t>(0, side - rw), 0, std::max<std::int64_t>(0, side - rh), 0}, 0.0);
  return x * 2.0 - 1.0;
}

at::Tensor preprocess_frames_u8(const at::Tensor& frames, std::int64_t side) {
  if (frames.dim() != 4 || frames.size(3) != 3) {
    std::ostringstream os;
    os << "smolvla preprocess: frames have shape " << frames.sizes() << ", expected [B, h, w, 3] uint8";
    throw std::invalid_argument(os.str());
  }
  return preprocess_images(frames.permute({0, 3, 1, 2}).to(torch::kFloat) / 255.0, side);
}

at::Tensor missing_camera(std::int64_t batch, std::int64_t side) { return torch::full({batch, 3, side, side}, -1.0); }

}  // namespace smolvla
}  // namespace guard
