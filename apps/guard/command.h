// Subcommand registry of the guard CLI. Each cmd_*.cpp file registers one
// setup function with GUARD_REGISTER_COMMAND; main() calls them all on the root
// app after creating the shared "bench" group, so adding a subcommand never
// touches main.cpp.
#pragma once

#include <CLI/CLI.hpp>

#include <cstdlib>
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

// Flag checks with a one-line message (CLI11's NonNegativeNumber / PositiveNumber print the
// whole double range): "--seed: expected a number >= 0, got '-1'".
inline std::string number_problem(const std::string& s, bool positive) {
  char* end = nullptr;
  const double v = std::strtod(s.c_str(), &end);
  const bool ok = !s.empty() && end == s.c_str() + s.size() && (positive ? v > 0 : v >= 0);
  return ok ? std::string() : std::string("expected a number ") + (positive ? "> 0" : ">= 0") + ", got '" + s + "'";
}
inline std::string unit_interval_problem(const std::string& s) {
  char* end = nullptr;
  const double v = std::strtod(s.c_str(), &end);
  const bool ok = !s.empty() && end == s.c_str() + s.size() && v > 0 && v < 1;
  return ok ? std::string() : "expected a number in (0, 1), got '" + s + "'";
}
inline const CLI::Validator OpenUnitInterval([](std::string& s) { return unit_interval_problem(s); }, "NUMBER in (0,1)");
inline const CLI::Validator NonNegative([](std::string& s) { return number_problem(s, false); }, "NUMBER>=0");
inline const CLI::Validator Positive([](std::string& s) { return number_problem(s, true); }, "NUMBER>0");

// --gripper of rollout, eval-policy and demo (GripperMode, loop_policy.h): one help text and one
// check, so the commands cannot drift apart. `default_note` ends the help (each command's default).
inline CLI::Option* add_gripper_option(CLI::App* cmd, std::string* target, const std::string& default_note) {
  return cmd->add_option("--gripper", *target,
                         "How the chunk's grip value is executed: continuous (clipped to [-1, 1]) or binary (+1 where "
                         "> 0, else -1, the expert's two commands); " + default_note)
      ->check(CLI::IsMember({"continuous", "binary"}));
}

// Writes text to path (replacing it); a file that cannot be opened, fully written or closed
// throws an error naming it, so a command never reports results it did not write.
void write_text(const std::filesystem::path& path, const std::string& text);

// Creates `dir` if needed and checks that files can be written into it, before a command does
// its work; a file in the way or a read-only place is a one-line error naming `flag`.
void require_output_dir(const std::filesystem::path& dir, const std::string& flag);

}  // namespace guard_cli

#define GUARD_CONCAT_INNER(a, b) a##b
#define GUARD_CONCAT(a, b) GUARD_CONCAT_INNER(a, b)
#define GUARD_REGISTER_COMMAND(fn) \
  static const int GUARD_CONCAT(guard_cmd_registered_, __LINE__) = ::guard_cli::register_command(fn)
