// Offscreen MuJoCo rendering on the CPU (Mesa llvmpipe) through EGL
// surfaceless or OSMesa, chosen at build time by GUARD_GL_BACKEND (private to
// guard_sim). Shadows, MSAA and reflections are off: they cost 5-40x on llvmpipe.
#pragma once

#include <mujoco/mujoco.h>

#include <cstdint>
#include <memory>
#include <vector>

namespace guard::sim::detail {

// One GL context plus MuJoCo's scene and render context for one model.
class Renderer {
 public:
  // Creates the context for images up to max_size x max_size. Sets the model's
  // offscreen buffer size and disables MSAA/shadows. Throws SimError.
  Renderer(mjModel* m, int max_size);
  ~Renderer();
  Renderer(const Renderer&) = delete;
  Renderer& operator=(const Renderer&) = delete;

  // Renders camera cam_id at size x size into out (size*size*3 bytes, RGB,
  // top row first).
  void render(const mjModel* m, mjData* d, int cam_id, int size, std::uint8_t* out);
  // Renders two cameras of the same state, building the scene's geometry once
  // (only the camera is recomputed for the second view).
  void render_pair(const mjModel* m, mjData* d, int cam_a, int cam_b, int size, std::uint8_t* out_a,
                   std::uint8_t* out_b);

 private:
  void make_current();
  // Draws the current scene into out (size*size*3, top row first).
  void draw(int size, std::uint8_t* out);
  struct Gl;
  std::unique_ptr<Gl> gl_;
  mjvScene scn_;
  mjrContext con_;
  mjvOption opt_;
  mjvCamera cam_;
  int max_size_;
  std::vector<std::uint8_t> flip_;  // bottom-up rows from mjr_readPixels
};

}  // namespace guard::sim::detail
