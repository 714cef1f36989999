// What a path is when it exists and is not a regular file, for loaders that must
// refuse it before open(): opening a FIFO for reading blocks until a writer
// appears, a directory reads as empty. Torch-free, header-only (the fuzz build
// compiles its users on their own).
#pragma once

#include <filesystem>
#include <string>
#include <system_error>

namespace guard::io {

// "a directory", "a FIFO", "a socket", "a device" or "something else" when `path`
// exists and is not a regular file; nullptr when it is one or does not exist
// (a missing path is left to the caller's open(), which reports it).
inline const char* non_regular_file_kind(const std::string& path) {
  namespace fs = std::filesystem;
  std::error_code ec;
  const auto st = fs::status(path, ec);
  if (ec || !fs::exists(st) || fs::is_regular_file(st)) return nullptr;
  return fs::is_directory(st)                                  ? "a directory"
         : fs::is_fifo(st)                                     ? "a FIFO"
         : fs::is_socket(st)                                   ? "a socket"
         : fs::is_character_file(st) || fs::is_block_file(st) ? "a device"
                                                               : "something else";
}

}  // namespace guard::io
