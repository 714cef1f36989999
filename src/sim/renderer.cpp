// Offscreen renderer: EGL surfaceless (default) or OSMesa.
#include "sim/renderer.h"

#include <algorithm>
#include <cstring>
#include <mutex>
#include <string>
#include <vector>

#include "guard/sim/sim_error.h"

#if defined(GUARD_GL_EGL)
#include <EGL/egl.h>
#include <EGL/eglext.h>
#elif defined(GUARD_GL_OSMESA)
#include <GL/osmesa.h>
#else
#error "define GUARD_GL_EGL or GUARD_GL_OSMESA (CMake: GUARD_GL_BACKEND)"
#endif

namespace guard::sim {

const char* gl_backend() {
#if defined(GUARD_GL_EGL)
  return "EGL";
#else
  return "OSMESA";
#endif
}

namespace detail {

#if defined(GUARD_GL_EGL)

namespace {
// One display per process; initialised once.
EGLDisplay egl_display() {
  static EGLDisplay display = EGL_NO_DISPLAY;
  static std::string error;
  static std::once_flag once;
  std::call_once(once, [] {
    auto get_platform_display =
        reinterpret_cast<PFNEGLGETPLATFORMDISPLAYEXTPROC>(eglGetProcAddress("eglGetPlatformDisplayEXT"));
    if (!get_platform_display) {
      error = "EGL: eglGetPlatformDisplayEXT is not available (install libegl-mesa0)";
      return;
    }
    EGLDisplay d = get_platform_display(EGL_PLATFORM_SURFACELESS_MESA, EGL_DEFAULT_DISPLAY, nullptr);
    if (d == EGL_NO_DISPLAY) {
      error = "EGL: no surfaceless Mesa display (install libegl-mesa0 libgl1-mesa-dri)";
      return;
    }
    EGLint major = 0, minor = 0;
    if (!eglInitialize(d, &major, &minor)) {
      error = "EGL: eglInitialize failed with error 0x" + std::to_string(eglGetError());
      return;
    }
    display = d;
  });
  if (display == EGL_NO_DISPLAY) throw SimError(error);
  return display;
}
}  // namespace

struct Renderer::Gl {
  EGLDisplay display = EGL_NO_DISPLAY;
  EGLContext context = EGL_NO_CONTEXT;
  Gl() {
    display = egl_display();
    // Surfaceless configs have no window bit (the default EGL_SURFACE_TYPE): ask for pbuffer.
    const EGLint config_attribs[] = {EGL_SURFACE_TYPE, EGL_PBUFFER_BIT, EGL_RED_SIZE, 8, EGL_GREEN_SIZE, 8, EGL_BLUE_SIZE, 8,
                                     EGL_ALPHA_SIZE, 8, EGL_DEPTH_SIZE, 24, EGL_STENCIL_SIZE, 8,
                                     EGL_RENDERABLE_TYPE, EGL_OPENGL_BIT, EGL_NONE};
    EGLConfig config;
    EGLint n = 0;
    if (!eglChooseConfig(display, config_attribs, &config, 1, &n) || n < 1)
      throw SimError("EGL: no RGBA8/depth24 OpenGL config on the surfaceless display");
    if (!eglBindAPI(EGL_OPENGL_API)) throw SimError("EGL: eglBindAPI(EGL_OPENGL_API) failed");
    context = eglCreateContext(display, config, EGL_NO_CONTEXT, nullptr);
    if (context == EGL_NO_CONTEXT)
      throw SimError("EGL: eglCreateContext failed with error 0x" + std::to_string(eglGetError()));
    make_current();
  }
  void make_current() {
    if (eglGetCurrentContext() == context) return;
    if (!eglMakeCurrent(display, EGL_NO_SURFACE, EGL_NO_SURFACE, context))
      throw SimError("EGL: eglMakeCurrent (surfaceless) failed with error 0x" + std::to_string(eglGetError()));
  }
  ~Gl() {
    if (context != EGL_NO_CONTEXT) {
      if (eglGetCurrentContext() == context) eglMakeCurrent(display, EGL_NO_SURFACE, EGL_NO_SURFACE, EGL_NO_CONTEXT);
      eglDestroyContext(display, context);
    }
  }
};

#else  // OSMesa

struct Renderer::Gl {
  OSMesaContext context = nullptr;
  std::vector<unsigned char> buffer;
  int size = 0;
  explicit Gl(int max_size) : size(max_size) {
    context = OSMesaCreateContextExt(OSMESA_RGBA, 24, 8, 0, nullptr);
    if (!context) throw SimError("OSMesa: OSMesaCreateContextExt failed");
    buffer.resize(static_cast<std::size_t>(size) * size * 4);
    make_current();
  }
  void make_current() {
    if (OSMesaGetCurrentContext() == context) return;
    if (!OSMesaMakeCurrent(context, buffer.data(), GL_UNSIGNED_BYTE, size, size))
      throw SimError("OSMesa: OSMesaMakeCurrent failed");
  }
  ~Gl() {
    if (context) OSMesaDestroyContext(context);
  }
};

#endif

Renderer::Renderer(mjModel* m, int max_size) : max_size_(max_size) {
  if (max_size < 1 || max_size > 4096) throw SimError("renderer: image size must be 1..4096, got " + std::to_string(max_size));
  // offscreen buffer at least the viewport; no MSAA, no shadow map
  m->vis.global.offwidth = std::max(m->vis.global.offwidth, max_size);
  m->vis.global.offheight = std::max(m->vis.global.offheight, max_size);
  m->vis.quality.offsamples = 0;
  m->vis.quality.shadowsize = 0;
#if defined(GUARD_GL_EGL)
  gl_ = std::make_unique<Gl>();
#else
  gl_ = std::make_unique<Gl>(std::max(m->vis.global.offwidth, m->vis.global.offheight));
#endif
  mjv_defaultScene(&scn_);
  mjr_defaultContext(&con_);
  mjv_defaultOption(&opt_);
  mjv_defaultCamera(&cam_);
  mjv_makeScene(m, &scn_, 1000);
  mjr_makeContext(m, &con_, mjFONTSCALE_100);
  if (!con_.offFBO) throw SimError("renderer: MuJoCo could not create its offscreen framebuffer");
  mjr_setBuffer(mjFB_OFFSCREEN, &con_);
  scn_.flags[mjRND_SHADOW] = 0;
  scn_.flags[mjRND_REFLECTION] = 0;
  scn_.flags[mjRND_SKYBOX] = 0;
  cam_.type = mjCAMERA_FIXED;
  opt_.geomgroup[5] = 0;  // parked objects (see Env) are moved to group 5
  opt_.sitegroup[4] = 0;  // the tcp marker
}

Renderer::~Renderer() {
  try {
    make_current();
  } catch (...) {
  }
  mjr_freeContext(&con_);
  mjv_freeScene(&scn_);
}

void Renderer::make_current() { gl_->make_current(); }

void Renderer::draw(int size, std::uint8_t* out) {
  scn_.flags[mjRND_SHADOW] = 0;
  scn_.flags[mjRND_REFLECTION] = 0;
  scn_.flags[mjRND_SKYBOX] = 0;
  const mjrRect viewport{0, 0, size, size};
  mjr_render(viewport, &scn_, &con_);
  const std::size_t row = static_cast<std::size_t>(size) * 3;
  flip_.resize(row * size);
  mjr_readPixels(flip_.data(), nullptr, viewport, &con_);
  for (int r = 0; r < size; ++r)
    std::memcpy(out + static_cast<std::size_t>(r) * row, flip_.data() + static_cast<std::size_t>(size - 1 - r) * row, row);
}

void Renderer::render(const mjModel* m, mjData* d, int cam_id, int size, std::uint8_t* out) {
  if (size < 1 || size > max_size_)
    throw SimError("renderer: size " + std::to_string(size) + " exceeds the buffer " + std::to_string(max_size_));
  make_current();
  mjr_setBuffer(mjFB_OFFSCREEN, &con_);
  cam_.fixedcamid = cam_id;
  mjv_updateScene(m, d, &opt_, nullptr, &cam_, mjCAT_ALL, &scn_);
  draw(size, out);
}

void Renderer::render_pair(const mjModel* m, mjData* d, int cam_a, int cam_b, int size, std::uint8_t* out_a,
                           std::uint8_t* out_b) {
  render(m, d, cam_a, size, out_a);
  cam_.fixedcamid = cam_b;
  mjv_updateCamera(m, d, &cam_, &scn_);
  draw(size, out_b);
}

}  // namespace detail
}  // namespace guard::sim
