// A test process's scratch folders under the system temp dir, removed when the process exits.
#pragma once

#include <unistd.h>

#include <filesystem>
#include <map>
#include <mutex>
#include <string>
#include <system_error>

namespace guard::testing {

// <temp>/<prefix><pid>, created on first use and removed (with everything in it) when the
// process that created it exits normally; one folder per prefix. A forked child that calls
// exit() leaves its parent's folders alone (only the creating pid removes them).
inline const std::filesystem::path& scratch_dir(const std::string& prefix) {
  struct Scratch {
    std::filesystem::path dir;
    pid_t owner = 0;
    Scratch() = default;
    Scratch(const Scratch&) = delete;
    Scratch& operator=(const Scratch&) = delete;
    ~Scratch() {
      if (owner != ::getpid()) return;
      std::error_code ec;
      std::filesystem::remove_all(dir, ec);
    }
  };
  static std::mutex mu;
  static std::map<std::string, Scratch> dirs;
  const std::lock_guard<std::mutex> lock(mu);
  Scratch& s = dirs[prefix];
  if (s.owner == 0) {
    s.dir = std::filesystem::temp_directory_path() / (prefix + std::to_string(::getpid()));
    s.owner = ::getpid();
  }
  std::filesystem::create_directories(s.dir);  // again if a test removed it
  return s.dir;
}

}  // namespace guard::testing
