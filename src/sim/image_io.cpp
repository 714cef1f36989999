// PNG writing/reading through libpng and simple image layout helpers.
#include "guard/sim/image_io.h"

#include <png.h>

#include <cstdio>
#include <cstring>
#include <memory>

#include "guard/sim/sim_error.h"

namespace guard::sim {
namespace {

struct FileCloser {
  void operator()(std::FILE* f) const {
    if (f) std::fclose(f);
  }
};
using FilePtr = std::unique_ptr<std::FILE, FileCloser>;

void check_image(const RgbImage& im, const std::string& what) {
  if (im.height <= 0 || im.width <= 0 ||
      im.pixels.size() != static_cast<std::size_t>(im.height) * static_cast<std::size_t>(im.width) * 3)
    throw SimError(what + ": expected an RGB image with height*width*3 bytes, got " + std::to_string(im.height) +
                   "x" + std::to_string(im.width) + " with " + std::to_string(im.pixels.size()) + " bytes");
}

}  // namespace

void write_png(const std::string& path, const RgbImage& image) {
  check_image(image, path);
  FilePtr f(std::fopen(path.c_str(), "wb"));
  if (!f) throw SimError(path + ": cannot open for writing");
  png_structp png = png_create_write_struct(PNG_LIBPNG_VER_STRING, nullptr, nullptr, nullptr);
  png_infop info = png ? png_create_info_struct(png) : nullptr;
  if (!png || !info) {
    png_destroy_write_struct(&png, &info);
    throw SimError(path + ": libpng could not allocate its structures");
  }
  if (setjmp(png_jmpbuf(png))) {
    png_destroy_write_struct(&png, &info);
    throw SimError(path + ": libpng failed while writing");
  }
  png_init_io(png, f.get());
  png_set_IHDR(png, info, static_cast<png_uint_32>(image.width), static_cast<png_uint_32>(image.height), 8,
               PNG_COLOR_TYPE_RGB, PNG_INTERLACE_NONE, PNG_COMPRESSION_TYPE_DEFAULT, PNG_FILTER_TYPE_DEFAULT);
  png_write_info(png, info);
  for (int r = 0; r < image.height; ++r)
    png_write_row(png, const_cast<png_bytep>(image.pixels.data() + static_cast<std::size_t>(r) * image.width * 3));
  png_write_end(png, nullptr);
  png_destroy_write_struct(&png, &info);
}

RgbImage read_png(const std::string& path) {
  FilePtr f(std::fopen(path.c_str(), "rb"));
  if (!f) throw SimError(path + ": cannot open for reading");
  unsigned char sig[8];
  if (std::fread(sig, 1, 8, f.get()) != 8 || png_sig_cmp(sig, 0, 8) != 0)
    throw SimError(path + ": expected a PNG file (bad signature)");
  png_structp png = png_create_read_struct(PNG_LIBPNG_VER_STRING, nullptr, nullptr, nullptr);
  png_infop info = png ? png_create_info_struct(png) : nullptr;
  if (!png || !info) {
    png_destroy_read_struct(&png, &info, nullptr);
    throw SimError(path + ": libpng could not allocate its structures");
  }
  RgbImage im;
  if (setjmp(png_jmpbuf(png))) {
    png_destroy_read_struct(&png, &info, nullptr);
    throw SimError(path + ": libpng failed while reading (truncated or damaged file?)");
  }
  png_init_io(png, f.get());
  png_set_sig_bytes(png, 8);
  png_read_info(png, info);
  const int color = png_get_color_type(png, info), depth = png_get_bit_depth(png, info);
  if (depth != 8 || (color != PNG_COLOR_TYPE_RGB && color != PNG_COLOR_TYPE_RGB_ALPHA)) {
    png_destroy_read_struct(&png, &info, nullptr);
    throw SimError(path + ": expected an 8-bit RGB or RGBA PNG");
  }
  im.width = static_cast<int>(png_get_image_width(png, info));
  im.height = static_cast<int>(png_get_image_height(png, info));
  const int channels = color == PNG_COLOR_TYPE_RGB ? 3 : 4;
  std::vector<std::uint8_t> row(static_cast<std::size_t>(im.width) * channels);
  im.pixels.resize(static_cast<std::size_t>(im.width) * im.height * 3);
  for (int r = 0; r < im.height; ++r) {
    png_read_row(png, row.data(), nullptr);
    for (int c = 0; c < im.width; ++c)
      for (int k = 0; k < 3; ++k)
        im.pixels[(static_cast<std::size_t>(r) * im.width + c) * 3 + k] = row[static_cast<std::size_t>(c) * channels + k];
  }
  png_destroy_read_struct(&png, &info, nullptr);
  return im;
}

RgbImage hstack(const std::vector<RgbImage>& images) {
  if (images.empty()) throw SimError("hstack: expected at least one image");
  RgbImage out;
  out.height = images[0].height;
  for (const auto& im : images) {
    check_image(im, "hstack");
    if (im.height != out.height) throw SimError("hstack: expected equal heights, got " + std::to_string(out.height) + " and " + std::to_string(im.height));
    out.width += im.width;
  }
  out.pixels.resize(static_cast<std::size_t>(out.width) * out.height * 3);
  int x0 = 0;
  for (const auto& im : images) {
    for (int r = 0; r < im.height; ++r)
      std::memcpy(out.pixels.data() + (static_cast<std::size_t>(r) * out.width + x0) * 3,
                  im.pixels.data() + static_cast<std::size_t>(r) * im.width * 3, static_cast<std::size_t>(im.width) * 3);
    x0 += im.width;
  }
  return out;
}

RgbImage grid(const std::vector<RgbImage>& images, int columns) {
  if (images.empty() || columns < 1) throw SimError("grid: expected at least one image and columns >= 1");
  const int h = images[0].height, w = images[0].width;
  const int n = static_cast<int>(images.size());
  const int rows = (n + columns - 1) / columns;
  const int cols = std::min(columns, n);
  RgbImage out;
  out.height = rows * h;
  out.width = cols * w;
  out.pixels.assign(static_cast<std::size_t>(out.width) * out.height * 3, 0);
  for (int i = 0; i < n; ++i) {
    const RgbImage& im = images[static_cast<std::size_t>(i)];
    check_image(im, "grid");
    if (im.height != h || im.width != w) throw SimError("grid: expected images of one size");
    const int y0 = (i / cols) * h, x0 = (i % cols) * w;
    for (int r = 0; r < h; ++r)
      std::memcpy(out.pixels.data() + (static_cast<std::size_t>(y0 + r) * out.width + x0) * 3,
                  im.pixels.data() + static_cast<std::size_t>(r) * w * 3, static_cast<std::size_t>(w) * 3);
  }
  return out;
}

RgbImage upscale(const RgbImage& image, int factor) {
  check_image(image, "upscale");
  if (factor < 1) throw SimError("upscale: factor must be >= 1");
  RgbImage out;
  out.height = image.height * factor;
  out.width = image.width * factor;
  out.pixels.resize(static_cast<std::size_t>(out.width) * out.height * 3);
  for (int r = 0; r < out.height; ++r)
    for (int c = 0; c < out.width; ++c)
      for (int k = 0; k < 3; ++k)
        out.pixels[(static_cast<std::size_t>(r) * out.width + c) * 3 + k] =
            image.pixels[(static_cast<std::size_t>(r / factor) * image.width + c / factor) * 3 + k];
  return out;
}

}  // namespace guard::sim
