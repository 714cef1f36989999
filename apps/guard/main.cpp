// guard: the command-line entry point. Subcommands live one per file
// (cmd_*.cpp) and register themselves; see command.h.
#include <malloc.h>

#include <cstdio>
#include <exception>
#include <stdexcept>

#include "command.h"

namespace guard_cli {

std::vector<CommandSetup>& command_registry() {
  static std::vector<CommandSetup> registry;
  return registry;
}

int register_command(CommandSetup fn) {
  command_registry().push_back(fn);
  return 0;
}

CLI::App& bench_group(CLI::App& root) { return *root.get_subcommand("bench"); }

void write_text(const std::filesystem::path& path, const std::string& text) {
  std::FILE* f = std::fopen(path.c_str(), "w");
  if (!f) throw std::runtime_error(path.string() + ": cannot write");
  const bool ok = std::fwrite(text.data(), 1, text.size(), f) == text.size();
  if (std::fclose(f) != 0 || !ok) throw std::runtime_error(path.string() + ": cannot write");
}

void require_output_dir(const std::filesystem::path& dir, const std::string& flag) {
  namespace fs = std::filesystem;
  std::error_code ec;
  if (fs::exists(dir, ec) && !fs::is_directory(dir, ec))
    throw std::runtime_error(flag + " " + dir.string() + ": exists and is not a folder, expected an output folder");
  fs::create_directories(dir, ec);
  if (ec) throw std::runtime_error(flag + " " + dir.string() + ": cannot create the folder (" + ec.message() + ")");
  const fs::path probe = dir / ".guard_write_probe";
  std::FILE* f = std::fopen(probe.c_str(), "w");
  if (!f) throw std::runtime_error(flag + " " + dir.string() + ": cannot write into the folder");
  std::fclose(f);
  fs::remove(probe, ec);
}

}  // namespace guard_cli

// libtorch allocates and frees its activations (hundreds of KiB each) on every
// forward/backward. With glibc's defaults such blocks come from fresh mmap()s
// and go back to the kernel when freed, so every training step and every
// chunk generation pays page faults and zero-filling for them (about a
// quarter of a training step, measured with perf). Keeping them on the heap
// (mmap only above 32 MiB, never trim) removes that cost; memory peaks are
// unchanged, the process just keeps what it has used.
static void keep_freed_memory_on_the_heap() {
  mallopt(M_MMAP_THRESHOLD, 32 * 1024 * 1024);
  mallopt(M_TRIM_THRESHOLD, 1 << 30);
}

int main(int argc, char** argv) {
  keep_freed_memory_on_the_heap();
  CLI::App app{"GUARD: runtime failure monitor for flow-matching VLA policies"};
  app.require_subcommand(1);
  CLI::App* bench = app.add_subcommand("bench", "Benchmarks that print JSON (ratios measured side by side)");
  bench->require_subcommand(1);
  for (auto setup : guard_cli::command_registry()) setup(app);
  try {
    app.parse(argc, argv);
  } catch (const CLI::ParseError& e) {
    if (e.get_exit_code() == 0) return app.exit(e);  // --help
    // one line, like every other error
    std::fprintf(stderr, "guard: error: %s (see --help)\n", e.what());
    return e.get_exit_code();
  } catch (const std::exception& e) {
    std::fprintf(stderr, "guard: error: %s\n", e.what());
    return 1;
  }
  return 0;
}
