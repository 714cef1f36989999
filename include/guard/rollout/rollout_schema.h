// The rollout-file schema (docs/rollout-format.md) as a checker, for rollouts
// recorded elsewhere (Python, another simulator, a real robot) before they go to
// `guard evaluate` or `guard fit-detector`: check_rollout_file names the first
// missing or malformed field (file, group/dataset path, what was expected, what
// was found), or returns a summary of the file (episodes, tasks, outcomes, and
// which evaluation methods it can feed). `guard check-rollouts FILE` prints it.
//
// It checks what the reader really needs (rollout::read_episode,
// eval::read_rollout_dataset, RolloutSet::validate): the root
// attributes, every complete episode's attributes and datasets with their
// dtype, rank and shape against the episode's n_chunks, values the streams
// may not hold (non-finite features and baseline inputs, token kinds outside
// 0..3, calibration flags other than 0/1), one type for task ids and one name
// per task id, and step shapes that agree between episodes.
// Torch-free (HDF5 only), so bindings can call it without the policy stack.
#pragma once

#include <cstdint>
#include <map>
#include <stdexcept>
#include <string>
#include <vector>

namespace guard::rollout {

// The schema versions the reader accepts: 1 (no run fingerprint) and 2 (the
// current one, runner.h's kRolloutFormatVersion).
inline constexpr int kRolloutSchemaMinVersion = 1;
inline constexpr int kRolloutSchemaVersion = 2;
// Column names of guard/<variant>/features, written as its "columns" attribute.
inline constexpr const char* kFeatureColumns = "S,B,E,G,theta,c,b";
// Column names of guard/<variant>/norms ("columns" attribute):
// ||r+||, ||r+ - r^-vis||, ||r+ - r^-lang||, ||r+ - r^-both||.
inline constexpr const char* kNormColumns = "r,r-vis,r-lang,r-both";

// The one error of the checker: one line "<file>: <path>: expected ..., found ...".
class RolloutSchemaError : public std::runtime_error {
 public:
  using std::runtime_error::runtime_error;
};

struct RolloutCheckOptions {
  // Methods the file must feed (names of guard evaluate --methods); empty: any,
  // and the summary says which it can feed. An unknown name is std::invalid_argument.
  std::vector<std::string> methods;
  // The GUARD variant behind the "guard" method (guard evaluate's default).
  std::string default_variant = "kv_top_10";
};

// Episodes of one task id.
struct RolloutTaskSummary {
  int task_id = 0;
  std::string name;
  int episodes = 0;
  int successes = 0;
};

struct RolloutCheckSummary {
  std::string path;
  int version = 0;
  int episodes = 0;                       // complete episode groups (the ones every reader sees)
  int skipped = 0;                        // ep_* groups without the complete marker (not read)
  int successes = 0;
  std::vector<RolloutTaskSummary> tasks;  // by task id
  std::vector<std::string> variants;      // GUARD variants of every episode, file order
  // The baselines' inputs (zeros when absent): embedding width E, pre-velocity
  // K x W, sampled chunks B x H, and whether all five datasets are in every episode.
  bool baselines = false;
  std::int64_t embed_dim = 0, flow_steps = 0, expert_width = 0, n_samples = 0, horizon = 0;
  std::vector<std::string> methods;              // methods the file can feed
  std::map<std::string, std::string> unfed;      // method -> why the file cannot feed it

  // The multi-line report `guard check-rollouts` prints.
  std::string text() const;
};

// The methods guard evaluate knows (baselines, GUARD, the reference rows), in
// its order, and the datasets each reads beyond GUARD's core.
std::vector<std::string> rollout_check_methods();

// Checks a rollout file; throws RolloutSchemaError naming the first problem
// (io::Hdf5Error, one line naming the file, where it is not an HDF5 file).
RolloutCheckSummary check_rollout_file(const std::string& path, const RolloutCheckOptions& options = {});

}  // namespace guard::rollout
