// Process-wide MuJoCo setup and model loading (private to guard_sim).
#pragma once

#include <mujoco/mujoco.h>

#include <cstdint>
#include <string>

namespace guard::sim::detail {

// Installs error/warning handlers once: fatal errors throw SimError instead of
// waiting on stdin; warnings are counted and the first few printed to stderr.
void install_mujoco_handlers();
// Warnings seen by the handler so far in this process.
std::int64_t mujoco_warning_count();

// Loads an MJCF file, or the built-in scene when path is empty. Throws
// SimError "<path>: MJCF error: <loader message>" on failure.
mjModel* load_model(const std::string& path);

}  // namespace guard::sim::detail
