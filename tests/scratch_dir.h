// A test process's scratch folder under the system temp dir, removed when the process exits.
#pragma once

#include <unistd.h>

#include <filesystem>
#include <string>
#include <system_error>

namespace guard::testing {

// <temp>/<prefix><pid>, created on first use and removed (with everything in it) at exit.
// Children that end with _exit() leave it to the parent.
inline const std::filesystem::path& scratch_dir(const std::string& prefix) {
  struct Scratch {
    std::filesystem::path dir;
    ~Scratch() {
      std::error_code ec;
      std::filesystem::remove_all(dir, ec);
    }
  };
  static const Scratch scratch{std::filesystem::temp_directory_path() / (prefix + std::to_string(::getpid()))};
  return scratch.dir;
}

}  // namespace guard::testing
