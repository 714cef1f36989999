// PNG output for rendered observations, so that a person can look at an
// episode (frames, side-by-side views, contact sheets).
#pragma once

#include <cstdint>
#include <string>
#include <vector>

namespace guard::sim {

// An 8-bit RGB image, rows top first.
struct RgbImage {
  int height = 0, width = 0;
  std::vector<std::uint8_t> pixels;  // (H, W, 3)
};

// Writes an RGB image as PNG; throws SimError naming the path on failure.
void write_png(const std::string& path, const RgbImage& image);
// Reads an 8-bit RGB or RGBA PNG (alpha dropped); throws SimError naming the path and the problem.
RgbImage read_png(const std::string& path);
// Places images left to right (all must share the height); throws on mismatch.
RgbImage hstack(const std::vector<RgbImage>& images);
// Arranges equally sized images in a grid of `columns` columns, padding the last row with black.
RgbImage grid(const std::vector<RgbImage>& images, int columns);
// Enlarges by an integer factor (nearest neighbour), for looking at 64x64 frames.
RgbImage upscale(const RgbImage& image, int factor);

}  // namespace guard::sim
