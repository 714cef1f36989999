// Subcommand registry of the guard CLI. Each cmd_*.cpp file registers one
// setup function with GUARD_REGISTER_COMMAND; main() calls them all on the root
// app after creating the shared "bench" group, so adding a subcommand never
// touches main.cpp.
#pragma once

#include <CLI/CLI.hpp>

#include <filesystem>
#include <string>
#include <vector>

namespace guard_cli {

using CommandSetup = void (*)(CLI::App& root);

// Returns the registered setup functions (in registration order).
std::vector<CommandSetup>& command_registry();

// Registers fn; returns a dummy value so it can initialise a static.
int register_command(CommandSetup fn);

// The "bench" subcommand group, created by main() before any setup runs.
CLI::App& bench_group(CLI::App& root);

// Writes text to path (replacing it); a file that cannot be opened, fully written or closed
// throws an error naming it, so a command never reports results it did not write.
void write_text(const std::filesystem::path& path, const std::string& text);

}  // namespace guard_cli

#define GUARD_CONCAT_INNER(a, b) a##b
#define GUARD_CONCAT(a, b) GUARD_CONCAT_INNER(a, b)
#define GUARD_REGISTER_COMMAND(fn) \
  static const int GUARD_CONCAT(guard_cmd_registered_, __LINE__) = ::guard_cli::register_command(fn)
