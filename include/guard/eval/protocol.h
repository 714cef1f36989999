// The comparison protocol (paper section 4 and appendix "Evaluation
// Benchmarks"), made valid for this benchmark:
//   - task-held-out splits (splits.h): each method is fitted on train, its
//     hyper-parameters chosen by ROC-AUC on selection, its online threshold
//     (GUARD: the conformal band) calibrated on the selection successes, and it
//     is reported on seen-test and unseen episodes it never saw;
//   - no episode-length leak: every episode is scored on the chunk steps every
//     episode of its task has (SAFE's t < task_min_step), and every method may
//     alarm only from the first step after GUARD's calibration window;
//   - reference rows that know only time ("length") or nothing ("chance");
//   - paired GUARD-minus-baseline differences with bootstrap intervals over
//     episodes (stratified by split and outcome), and splits won;
//   - GUARD's variants (Table 2, the embedding target, leave-one-feature-out)
//     refit each split's chosen configuration with several seeds.
#pragma once

#include <cstddef>
#include <functional>
#include <nlohmann/json.hpp>
#include <string>
#include <vector>

#include "guard/baselines/guard_scorer.h"
#include "guard/detect/search.h"
#include "guard/eval/rollout_dataset.h"
#include "guard/eval/splits.h"

namespace guard::eval {

// Which steps an episode is scored on.
enum class Horizon {
  kTaskMin,   // t < task_min_step: the shortest episode of the task (the valid protocol)
  kEpisode,   // every step of the episode (leaks length: failures run to the step limit)
};

struct EvalConfig {
  SplitConfig splits;
  // What a split holds out: "tasks" (n_unseen tasks) or "skills" (n_unseen whole skills, every
  // task whose TaskSpec::skill is one of them: a monitor meets a skill it never saw).
  std::string hold_out = "tasks";
  std::vector<std::string> methods;        // make_scorer names; empty = the references and every method
  std::size_t budget = 6;                  // configurations tried per baseline (strided subset of its grid)
  // Optimiser steps per configuration of every learned method (SAFE-MLP/LSTM, LogpZO, FIPER and
  // GUARD): each trains until this many parameter updates or its own stop (GUARD's and FIPER's
  // early stopping), so every learned search has the same budget of configurations x steps. 0: no
  // cap (each method's own epochs). Recorded in results.json.
  int optimizer_steps = 0;
  // Keys merged into every grid point of a method, e.g. {"safe_lstm": {"epochs": 100}}
  // to cap training for a budget (recorded in results.json).
  nlohmann::json overrides = nlohmann::json::object();
  SearchSpace guard_space = SearchSpace::paper_manipulation({{3, 8}, {4, 8}, {5, 8}, {6, 8}});
  std::size_t guard_budget = 6;            // GUARD configurations tried (seeded subset of guard_space)
  TrainConfig guard_train;                 // GUARD settings not searched (epochs, patience, ...)
  std::vector<double> alphas = {0.05, 0.10};                       // reported conformal levels
  std::vector<double> alpha_sweep = {0.01, 0.02, 0.05, 0.1, 0.15, 0.2, 0.3, 0.4, 0.5};
  Horizon horizon = Horizon::kTaskMin;     // the headline's scoring horizon
  // Selection and headline metric: ROC-AUC within tasks (pairs of one task only), which no
  // per-task horizon can move (the length row gives exactly 0.5), or the paper's pooled ROC-AUC,
  // which the tasks' different horizons and success rates confound (reported beside it).
  bool within_task = true;
  int min_monitored = 3;                   // tasks monitored for fewer chunk steps are left out (named)
  bool whole_episode_table = true;         // also report the chosen runs on whole episodes (leaks length)
  bool table2 = true;                      // rho / selection-mode variants
  bool embedding_target = true;            // token-embedding saliency target
  bool leave_one_out = true;               // retrain without each of the 7 features
  int variant_seeds = 3;                   // refits per variant and split (training seeds)
  int bootstrap = 2000;                    // bootstrap resamples of every interval
  int chance_draws = 1000;                 // draws of the chance row's null distribution (0: none)
  std::uint64_t bootstrap_seed = 0;
  int threads = 0;                         // libtorch intra-op threads while it runs (0: leave as set); recorded
  int jobs = 1;                            // splits fitted side by side (every method and GUARD's
                                           // variant refits; the same numbers as jobs = 1)
  std::function<void(const std::string&)> log;  // progress lines (may be empty)

  // Every problem (unknown method, empty lists, alphas outside (0, 1), ...).
  std::vector<std::string> problems() const;
  // The budget of `guard demo` (reduced and --full): kQuickOptimizerSteps optimiser steps per
  // configuration for every learned method, epoch caps that do not bind before it (GUARD 60,
  // SAFE 100, LogpZO 50, FIPER 30) and FIPER's networks at width 256/64; the settings land in
  // results.json under protocol.optimizer_steps and protocol.overrides.
  void use_quick_budget();
  static constexpr int kQuickOptimizerSteps = 50;
};

// GUARD's candidate settings of one search (a seeded subset of guard_space within
// guard_budget, trained with guard_train), in the order the protocol tries them.
std::vector<baselines::GuardScorerConfig> guard_search_configs(const EvalConfig& config);

// A fitted (and, for its alarms, calibrated) scorer's reported metrics on some episodes, as
// every part of results.json gives them: {roc_auc, within_task_auc, tpr, tnr,
// balanced_accuracy, balanced_accuracy_within_task, detection_time, n}, alarms from the first
// step after GUARD's calibration window.
nlohmann::json part_metrics(const baselines::FailureScorer& scorer, const baselines::RolloutSet& set,
                            const std::vector<std::size_t>& indices);

// One line of scores.jsonl: a method's episode score of one episode on one split.
struct ScoreRow {
  std::string method;
  int split = 0;
  std::size_t episode = 0;  // index in the rollout file (file order)
  std::string id;
  int task_id = 0;
  bool failed = false;
  std::string role;         // "train" | "selection" | "seen-test" | "unseen"
  double score = 0;         // on the headline horizon
};

// Runs everything; returns results.json's content (every number, the chosen
// configurations, the split composition, horizons, budgets, seeds, per-task
// success, the paired differences, the premise statistics). With `scores`,
// also every (method, split, episode) score.
nlohmann::json run_protocol(const RolloutDataset& data, const EvalConfig& config, std::vector<ScoreRow>* scores = nullptr);

// The search spread over processes (guard evaluate --unit, guard slurm evaluate): a unit is
// `count` consecutive configurations of one method's search on one split. It fits them, keeps
// the best by selection ROC-AUC, and calibrates and scores that one exactly as the one-process
// search would, so the merge (run_protocol with the partials) picks across a split's units and
// gives the same results.json as run_protocol alone (timings aside).
struct SearchUnit {
  std::string method;
  int split = 0;
  std::size_t first = 0, count = 0;  // configurations [first, first + count) of the method's search
};

// The units of an evaluation in their fixed order (method, split, block); configs_per_unit 0
// puts a method's whole search on one split in one unit.
std::vector<SearchUnit> search_units(const RolloutDataset& data, const EvalConfig& config, std::size_t configs_per_unit);

// A partial result and where it came from (named in errors).
struct SearchPartial {
  std::string source;
  nlohmann::json result;
};

// Runs unit `unit`: the partial result (JSON) the merge reads. It carries the evaluation's
// settings (the data's summary, horizons, protocol, splits, methods and units) so a merge
// refuses a partial of another run.
nlohmann::json run_search_unit(const RolloutDataset& data, const EvalConfig& config, std::size_t configs_per_unit,
                               std::size_t unit);

// GUARD's variant refits (Table 2, saliency target, leave-one-out) spread the same way: a
// variant unit is one variant on one split (its variant_seeds refits of the split's chosen
// configuration), which it reads from the search units' partials (all of them). 0 without GUARD.
std::size_t variant_unit_count(const RolloutDataset& data, const EvalConfig& config);
nlohmann::json run_variant_unit(const RolloutDataset& data, const EvalConfig& config,
                                const std::vector<SearchPartial>& search_partials, std::size_t unit);

// run_protocol with the search read from every unit's partial result (any order) instead of
// fitted here, and GUARD's variants too when the partials include every variant unit's; the
// rest (differences, chance, premise) is computed as usual. Throws, naming them, on missing
// units and on partials of other settings.
nlohmann::json run_protocol(const RolloutDataset& data, const EvalConfig& config, std::vector<ScoreRow>* scores,
                            const std::vector<SearchPartial>& partials);

// Writes scores.jsonl (one JSON object per row); throws naming the file.
void write_scores_jsonl(const std::string& path, const std::vector<ScoreRow>& rows);

// The premise at the probe level, from the rollouts alone (no classifier): per
// task and outcome, the mean S of the top, random and least-salient KV variants
// at rho 10 % and the share of chunk steps where S_top > S_random > S_least,
// each with a bootstrap interval over episodes; and the attention entropy E (the
// stream's feature 2, head-averaged over the last cross-attention layer) against
// its bound ln N, N the episode's attended positions (data.attended_positions;
// absent when those are not known). Empty when the file lacks a variant.
nlohmann::json premise_statistics(const RolloutDataset& data, int n_resamples, std::uint64_t seed);

// The chance row's null distribution: for draws d = 0..n_draws-1, the mean over
// `parts` (one list of reported episodes per split) of the ROC-AUC of the score
// chance_uniform(id, d) (within tasks or pooled; splits where it is undefined are
// left out). Draw 0 is the chance row itself (its seed 0), so the spread of these
// means is how far a score that knows nothing moves Table 1 on these episodes.
std::vector<double> chance_split_means(const baselines::RolloutSet& set,
                                       const std::vector<std::vector<std::size_t>>& parts, int n_draws, bool within);

// Per task: the scoring cut (task_min_step, chunk steps), GUARD's first
// post-calibration step, and the monitored horizon between them.
struct TaskHorizon {
  int task_id = 0;
  std::size_t cut = 0, first_alarm_step = 0, monitored = 0;
  std::size_t episodes = 0;
};
std::vector<TaskHorizon> task_horizons(const baselines::RolloutSet& set);

}  // namespace guard::eval
