// guard tasks [--suite S] [--json]: the benchmark's tasks (id, skill, scene family, split, step
// limit, wordings, success rule), so a --tasks list can be written without reading the source.
#include <cstdio>
#include <memory>
#include <nlohmann/json.hpp>
#include <string>

#include "command.h"
#include "guard/sim/tasks.h"

namespace {

struct Options {
  std::string suite = "all";
  bool json = false;
};

void run(const Options& o) {
  std::vector<const guard::sim::TaskSpec*> tasks;
  if (o.suite == "all") {
    for (const auto& t : guard::sim::all_tasks()) tasks.push_back(&t);
  } else {
    for (const auto& t : guard::sim::suite_tasks(o.suite)) tasks.push_back(&t);  // throws naming the suites
  }
  if (o.json) {
    nlohmann::json out = nlohmann::json::array();
    for (const auto* t : tasks)
      out.push_back({{"id", t->id},
                     {"index", guard::sim::task_index(t->id)},
                     {"suite", t->suite},
                     {"skill", t->skill},
                     {"family", t->family},
                     {"split", t->split},
                     {"max_steps", t->max_steps},
                     {"subgoals", t->goals.size()},
                     {"instructions", t->instructions},
                     {"success_rule", t->success_rule}});
    std::printf("%s\n", out.dump(2).c_str());
    return;
  }
  std::printf("%-5s %-34s %-14s %-13s %-10s %-21s %5s  %s\n", "index", "id", "suite", "skill", "family", "split", "steps",
              "instruction (first wording; more with --json)");
  for (const auto* t : tasks)
    std::printf("%-5d %-34s %-14s %-13s %-10s %-21s %5d  %s\n", guard::sim::task_index(t->id), t->id.c_str(),
                t->suite.c_str(), t->skill.c_str(), t->family.empty() ? "-" : t->family.c_str(), t->split.c_str(),
                t->max_steps, t->instruction.c_str());
}

void setup(CLI::App& root) {
  auto o = std::make_shared<Options>();
  auto* cmd = root.add_subcommand("tasks", "List the benchmark's tasks (ids for --tasks, skills, splits, wordings)");
  cmd->add_option("--suite", o->suite, "tabletop, tabletop-goal or all")->capture_default_str();
  cmd->add_flag("--json", o->json, "Every field as JSON, every wording included");
  cmd->callback([o] { run(*o); });
}

}  // namespace

GUARD_REGISTER_COMMAND(setup);
