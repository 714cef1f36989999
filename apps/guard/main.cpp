// guard: the command-line entry point. Subcommands live one per file
// (cmd_*.cpp) and register themselves; see command.h.
#include <cstdio>
#include <exception>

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

}  // namespace guard_cli

int main(int argc, char** argv) {
  CLI::App app{"GUARD: runtime failure monitor for flow-matching VLA policies"};
  app.require_subcommand(1);
  CLI::App* bench = app.add_subcommand("bench", "Benchmarks that print JSON (ratios measured side by side)");
  bench->require_subcommand(1);
  for (auto setup : guard_cli::command_registry()) setup(app);
  try {
    app.parse(argc, argv);
  } catch (const CLI::ParseError& e) {
    return app.exit(e);
  } catch (const std::exception& e) {
    std::fprintf(stderr, "guard: error: %s\n", e.what());
    return 1;
  }
  return 0;
}
