// The comparison protocol's flags, shared by `guard evaluate` and `guard demo`
// so they mean the same in both.
#pragma once

#include <CLI/CLI.hpp>

#include <string>

#include "command.h"
#include "guard/eval/protocol.h"

namespace guard_cli {

struct ProtocolFlags {
  int splits = 10;
  int unseen_per_split = 3;
  std::string hold_out = "tasks";
  int variant_seeds = 0;  // 0: the command's default (3; the reduced guard demo 1)
  int bootstrap = 2000;
  std::string horizon = "task_min";
  int min_monitored = 3;
  int jobs = 2;     // splits fitted side by side (same numbers as 1)
  int threads = 1;  // libtorch threads per job
  int optimizer_steps = -1;  // -1: the command's budget (guard demo and --quick: EvalConfig::kQuickOptimizerSteps; else none)

  void add_to(CLI::App* cmd) {
    cmd->add_option("--splits", splits, "Task-held-out splits (distinct held-out task sets)")->check(guard_cli::Positive)->capture_default_str();
    cmd->add_option("--unseen-per-split", unseen_per_split, "Tasks (or, with --hold-out skills, skills) held out per split")
        ->check(guard_cli::Positive)->capture_default_str();
    cmd->add_option("--hold-out", hold_out,
                    "What a split holds out: tasks, or skills (every task of a held-out skill; e.g. --hold-out skills "
                    "--unseen-per-split 1 --splits 7 is leave-one-skill-out on tabletop-goal)")
        ->check(CLI::IsMember({"tasks", "skills"}))->capture_default_str();
    cmd->add_option("--variant-seeds", variant_seeds,
                    "Training seeds of every Table 2 / leave-one-out / saliency-target refit (default 3; the reduced guard demo 1)")
        ->check(guard_cli::Positive);
    cmd->add_option("--bootstrap", bootstrap, "Bootstrap resamples of every interval")->check(guard_cli::NonNegative)->capture_default_str();
    cmd->add_option("--horizon", horizon,
                    "Scored steps: task_min (t < the task's shortest episode, no length leak) or episode (whole episodes, leaks length)")
        ->check(CLI::IsMember({"task_min", "episode"}))->capture_default_str();
    cmd->add_option("--eval-jobs", jobs, "Splits fitted side by side in the comparison (same numbers as 1)")
        ->check(guard_cli::Positive)->capture_default_str();
    cmd->add_option("--eval-threads", threads, "libtorch threads of every fit in the comparison (results depend on it; recorded)")
        ->check(guard_cli::Positive)->capture_default_str();
    cmd->add_option("--optimizer-steps", optimizer_steps,
                    "Optimiser steps per configuration of every learned method, GUARD included (0: no cap, each method's own "
                    "epochs; default: " + std::to_string(guard::eval::EvalConfig::kQuickOptimizerSteps) +
                        " in guard demo and with --quick, else no cap)")
        ->check(guard_cli::NonNegative);
    cmd->add_option("--min-monitored", min_monitored, "Tasks monitored for fewer chunk steps after the calibration window are left out")
        ->check(guard_cli::Positive)->capture_default_str();
  }
  void apply(guard::eval::EvalConfig& c, int default_variant_seeds = 3) const {
    c.splits.n_splits = splits;
    c.splits.n_unseen = unseen_per_split;
    c.hold_out = hold_out;
    c.variant_seeds = variant_seeds > 0 ? variant_seeds : default_variant_seeds;
    c.bootstrap = bootstrap;
    c.horizon = horizon == "episode" ? guard::eval::Horizon::kEpisode : guard::eval::Horizon::kTaskMin;
    c.min_monitored = min_monitored;
    c.threads = threads;
    c.jobs = jobs;
    if (optimizer_steps >= 0) c.optimizer_steps = optimizer_steps;
  }
};

}  // namespace guard_cli
