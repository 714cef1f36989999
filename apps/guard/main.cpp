// guard: the command-line entry point. Subcommands live one per file
// (cmd_*.cpp) and register themselves; see command.h.
#include <dlfcn.h>
#include <malloc.h>
#include <torch/version.h>

#include <algorithm>
#include <climits>
#include <cstdio>
#include <cstdlib>
#include <exception>
#include <stdexcept>

#include "command.h"
#include "guard/sim/env.h"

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

namespace {

// The library that provides BLAS's dgemm_ to this process, symlinks resolved
// (Debian's alternatives: reference BLAS or OpenBLAS behind libblas.so.3).
std::string active_blas() {
  void* sym = dlsym(RTLD_DEFAULT, "dgemm_");
  Dl_info info;
  if (!sym || !dladdr(sym, &info) || !info.dli_fname) return "unknown (no dgemm_ in the process)";
  char resolved[PATH_MAX];
  return realpath(info.dli_fname, resolved) ? std::string(resolved) : std::string(info.dli_fname);
}

std::string version_text() {
  return std::string("guard ") + GUARD_VERSION + " (libtorch " + TORCH_VERSION + ", MuJoCo " + guard::sim::mujoco_version() +
         ", " + guard::sim::gl_backend() + ", BLAS " + active_blas() + ")";
}

// Edit distance, for "did you mean".
std::size_t distance(const std::string& a, const std::string& b) {
  std::vector<std::size_t> row(b.size() + 1);
  for (std::size_t j = 0; j <= b.size(); ++j) row[j] = j;
  for (std::size_t i = 1; i <= a.size(); ++i) {
    std::size_t diag = row[0];
    row[0] = i;
    for (std::size_t j = 1; j <= b.size(); ++j) {
      const std::size_t up = row[j];
      row[j] = std::min({row[j] + 1, row[j - 1] + 1, diag + (a[i - 1] == b[j - 1] ? 0 : 1)});
      diag = up;
    }
  }
  return row[b.size()];
}

// " (did you mean X?)" when `word` is close to a subcommand of `app`, else the list of them.
std::string suggestion(const CLI::App& app, const std::string& word) {
  std::string best, all;
  std::size_t best_d = SIZE_MAX;
  for (const auto* sub : app.get_subcommands({})) {
    const std::string& name = sub->get_name();
    all += (all.empty() ? "" : ", ") + name;
    const std::size_t d = distance(word, name);
    if (d < best_d) best_d = d, best = name;
  }
  if (!best.empty() && best_d <= std::max<std::size_t>(2, word.size() / 3)) return " (did you mean '" + best + "'?)";
  return " (commands: " + all + ")";
}

}  // namespace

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
  app.option_defaults()->always_capture_default();  // every --help shows each option's default
  app.set_version_flag("--version", version_text, "Print guard's version, the libtorch and MuJoCo versions and the active BLAS");
  CLI::App* bench = app.add_subcommand("bench", "Benchmarks that print JSON (ratios measured side by side)");
  bench->require_subcommand(1);
  for (auto setup : guard_cli::command_registry()) setup(app);
  try {
    app.parse(argc, argv);
  } catch (const CLI::ParseError& e) {
    if (e.get_exit_code() == 0) return app.exit(e);  // --help, --version
    // an unknown command: the closest one (commands of "bench" when it came after it)
    if (argc > 1) {
      const CLI::App* scope = &app;
      int k = 1;
      if (std::string(argv[1]) == "bench" && argc > 2) scope = bench, k = 2;
      if (argv[k][0] != '-') {
        bool known = false;
        for (const auto* sub : scope->get_subcommands({})) known = known || sub->get_name() == argv[k];
        if (!known) {
          std::fprintf(stderr, "guard: error: unknown command '%s'%s\n", argv[k], suggestion(*scope, argv[k]).c_str());
          return e.get_exit_code();
        }
      }
    }
    // one line, like every other error
    std::fprintf(stderr, "guard: error: %s (see --help)\n", e.what());
    return e.get_exit_code();
  } catch (const std::exception& e) {
    std::fprintf(stderr, "guard: error: %s\n", e.what());
    return 1;
  }
  return 0;
}
