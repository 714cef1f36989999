// MuJoCo handlers and model loading.
#include "sim/mujoco_runtime.h"

#include <atomic>
#include <cstdio>
#include <memory>
#include <mutex>

#include "guard/sim/env.h"
#include "guard/sim/sim_error.h"

namespace guard::sim::detail {
namespace {

std::atomic<std::int64_t> g_warnings{0};

// MuJoCo calls this for fatal errors; throwing unwinds through MuJoCo's C
// frames (built with unwind tables on x86-64), which beats its default of
// printing "Press Enter to exit..." and blocking on stdin.
void on_error(const char* msg) { throw SimError(std::string("mujoco: fatal error: ") + msg); }

void on_warning(const char* msg) {
  const std::int64_t n = ++g_warnings;
  if (n <= 5) std::fprintf(stderr, "mujoco: warning: %s\n", msg);
  if (n == 5) std::fprintf(stderr, "mujoco: further warnings are counted, not printed\n");
}

}  // namespace

void install_mujoco_handlers() {
  static std::once_flag once;
  std::call_once(once, [] {
    mju_user_error = on_error;
    mju_user_warning = on_warning;
  });
}

std::int64_t mujoco_warning_count() { return g_warnings.load(); }

mjModel* load_model(const std::string& path) {
  install_mujoco_handlers();
  char err[1024] = {0};
  mjModel* m = nullptr;
  if (path.empty()) {
    const std::string& xml = builtin_scene_xml();
    auto vfs = std::make_unique<mjVFS>();  // ~2 MB: keep it off the stack
    mj_defaultVFS(vfs.get());
    const char* name = "tabletop.xml";
    if (mj_makeEmptyFileVFS(vfs.get(), name, static_cast<int>(xml.size())) != 0)
      throw SimError("built-in scene: cannot allocate the MuJoCo virtual file");
    const int idx = mj_findFileVFS(vfs.get(), name);
    std::copy(xml.begin(), xml.end(), static_cast<char*>(vfs->filedata[idx]));
    m = mj_loadXML(name, vfs.get(), err, sizeof(err));
    mj_deleteVFS(vfs.get());
    if (!m) throw SimError(std::string("built-in scene (assets/sim/tabletop.xml): MJCF error: ") + err);
  } else {
    if (std::FILE* f = std::fopen(path.c_str(), "rb")) {
      std::fclose(f);
    } else {
      throw SimError(path + ": cannot open the scene file (expected an MJCF .xml file)");
    }
    m = mj_loadXML(path.c_str(), nullptr, err, sizeof(err));
    if (!m) {
      std::string msg = err;
      for (char& c : msg)
        if (c == '\n') c = ' ';
      throw SimError(path + ": MJCF error: " + msg);
    }
  }
  if (err[0]) std::fprintf(stderr, "mujoco: load warning: %s\n", err);
  return m;
}

}  // namespace guard::sim::detail
