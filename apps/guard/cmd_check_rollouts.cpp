// guard check-rollouts FILE [--methods ...] [--variant NAME]: checks a rollout
// file against the schema (docs/rollout-format.md) before guard evaluate or
// guard fit-detector reads it. A bad file: one line naming the file, the
// group/dataset or attribute, what was expected and what was found, exit 1.
// A good one: a summary (episodes, tasks, outcomes, which methods it can feed), exit 0.
#include <cstdio>
#include <string>
#include <vector>

#include "command.h"
#include "guard/rollout/rollout_schema.h"

namespace {

struct Options {
  std::string file;
  std::vector<std::string> methods;
  std::string variant = "kv_top_10";
};

void run(const Options& o) {
  guard::rollout::RolloutCheckOptions opt;
  opt.methods = o.methods;
  opt.default_variant = o.variant;
  const auto summary = guard::rollout::check_rollout_file(o.file, opt);
  std::fputs(summary.text().c_str(), stdout);
}

void setup(CLI::App& root) {
  auto o = std::make_shared<Options>();
  auto* cmd = root.add_subcommand("check-rollouts",
                                  "Check a rollout file (recorded here or elsewhere) against the schema of "
                                  "docs/rollout-format.md; print what it holds and which methods it can feed");
  cmd->add_option("file", o->file, "The HDF5 rollout file")->required();
  cmd->add_option("--methods", o->methods, "Methods the file must feed (guard evaluate's names; default: report which it can)")
      ->delimiter(',');
  cmd->add_option("--variant", o->variant, "The GUARD variant behind the guard method");
  cmd->callback([o] { run(*o); });
}

GUARD_REGISTER_COMMAND(setup);

}  // namespace
