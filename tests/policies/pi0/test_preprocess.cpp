// Pi0's image preprocessing against closed forms: a constant frame stays
// constant (x * 2 - 1) inside and the padding is -1, centred (floor(pad / 2)
// on the top / left, the odd row / column on the bottom / right), the aspect is kept; a linear ramp downsampled 4x has
// the bilinear (align_corners false) values a (4 i + 1.5) + b; a frame of the
// tower's size is only mapped, pixel for pixel.
#include <gtest/gtest.h>
#include <torch/torch.h>

#include <cmath>

#include "guard/policies/pi0/preprocess.h"

using namespace guard::pi0;

namespace {

// Columns [c0, c1) and rows [r0, r1) of every channel of image 0 equal v (float tolerance).
void expect_block(const at::Tensor& x, std::int64_t r0, std::int64_t r1, std::int64_t c0, std::int64_t c1, double v,
                  const char* what) {
  if (r1 <= r0 || c1 <= c0) return;
  auto b = x[0].narrow(1, r0, r1 - r0).narrow(2, c0, c1 - c0);
  EXPECT_LT((b - v).abs().max().item<double>(), 1e-6) << what << " rows [" << r0 << ", " << r1 << ") cols [" << c0 << ", "
                                                      << c1 << ")";
}

}  // namespace

TEST(Pi0Preprocess, ConstantFrameKeepsItsValueAndTheCentredPaddingIsMinusOne) {
  struct Case {
    std::int64_t h, w, side, rh, rw;
  };
  // ratio = max(w, h) / side; int(h / ratio) x int(w / ratio)
  for (const Case c : {Case{24, 16, 16, 16, 10}, Case{20, 9, 16, 16, 7}, Case{9, 20, 16, 7, 16}, Case{6, 4, 12, 12, 8}}) {
    const ResizedSize r = resized_size(c.h, c.w, c.side);
    EXPECT_EQ(r.height, c.rh) << c.h << "x" << c.w;
    EXPECT_EQ(r.width, c.rw) << c.h << "x" << c.w;
    // aspect kept to within one pixel
    EXPECT_NEAR(static_cast<double>(r.width) / r.height, static_cast<double>(c.w) / c.h, 1.0 / std::min(r.width, r.height));
    const double v = 0.3;
    const auto x = preprocess_images(torch::full({2, 3, c.h, c.w}, v), c.side);
    ASSERT_EQ(x.sizes(), (std::vector<std::int64_t>{2, 3, c.side, c.side}));
    const std::int64_t top = (c.side - c.rh) / 2, left = (c.side - c.rw) / 2;
    expect_block(x, top, top + c.rh, left, left + c.rw, 2 * v - 1, "image");
    expect_block(x, 0, top, 0, c.side, kImagePadValue, "top padding");
    expect_block(x, top + c.rh, c.side, 0, c.side, kImagePadValue, "bottom padding");
    expect_block(x, 0, c.side, 0, left, kImagePadValue, "left padding");
    expect_block(x, 0, c.side, left + c.rw, c.side, kImagePadValue, "right padding");
  }
}

TEST(Pi0Preprocess, RampDownsampledHasTheBilinearClosedForm) {
  // the tabletop case: a 64 x 64 frame into the tiny tower's 16; scale 4, source column of
  // output column i = (i + 0.5) * 4 - 0.5 = 4 i + 1.5 (align_corners false, inside the frame)
  const std::int64_t S = 64, side = 16;
  auto ramp = (torch::arange(S, torch::kFloat) / (S - 1)).view({1, 1, 1, S}).expand({1, 3, S, S}).contiguous();
  const auto x = preprocess_images(ramp, side);
  ASSERT_EQ(x.sizes(), (std::vector<std::int64_t>{1, 3, side, side}));
  for (std::int64_t i = 0; i < side; ++i) {
    const double want = 2.0 * (4.0 * i + 1.5) / (S - 1) - 1.0;
    EXPECT_LT((x[0].select(2, i) - want).abs().max().item<double>(), 1e-5) << "column " << i;
  }
}

TEST(Pi0Preprocess, FrameOfTheTowerSizeIsOnlyMapped) {
  const std::int64_t side = 8;
  auto frames = torch::randint(0, 256, {2, side, side, 3}, torch::kLong).to(torch::kUInt8);
  const auto x = preprocess_frames_u8(frames, side);
  ASSERT_EQ(x.sizes(), (std::vector<std::int64_t>{2, 3, side, side}));
  const auto want = frames.permute({0, 3, 1, 2}).to(torch::kFloat) / 255.0 * 2.0 - 1.0;
  EXPECT_EQ((x - want).abs().max().item<double>(), 0.0);
  EXPECT_GE(x.min().item<double>(), -1.0);
  EXPECT_LE(x.max().item<double>(), 1.0);
}

TEST(Pi0Preprocess, MisshapenInputsAreNamed) {
  try {
    preprocess_frames_u8(torch::zeros({2, 8, 8}, torch::kUInt8), 16);
    FAIL();
  } catch (const std::invalid_argument& e) {
    EXPECT_NE(std::string(e.what()).find("[B, h, w, 3]"), std::string::npos) << e.what();
  }
  EXPECT_THROW(preprocess_images(torch::zeros({1, 4, 8, 8}), 16), std::invalid_argument);
}
