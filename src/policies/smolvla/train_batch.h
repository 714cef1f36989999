// What the training stages share (private to guard_policies): the seeded
// draw of a step's (demo, frame) pairs grouped by instruction, and the prefix
// inputs of one group (frames preprocessed with the random-shift augmentation,
// normalised state with optional noise, the group's language tokens). The
// action stage (train.cpp) adds the action chunks, the VLM stage
// (vlm_stage.cpp) the grounding rows. The policy-neutral pieces (group_images,
// group_states, add_state_noise, group_action_chunks, flow_matching_terms,
// fit_mean_std, the training-state files) also serve the Pi0 trainer
// (pi0/train.cpp), so both trainers draw the same batches and the same loss.
#pragma once

#include <ATen/core/Generator.h>
#include <nlohmann/json.hpp>

#include <cstdint>
#include <filesystem>
#include <functional>
#include <map>
#include <random>
#include <string>
#include <utility>
#include <vector>

#include "guard/policies/smolvla/train.h"

namespace guard {
namespace smolvla {
namespace detail {

// SplitMix-style mixing of two words (per-step seeds of the generators).
inline std::uint64_t mix(std::uint64_t a, std::uint64_t b) {
  std::uint64_t z = a * 0x9E3779B97F4A7C15ull + b + 0x632BE59BD9B4E019ull;
  z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
  z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
  return z ^ (z >> 31);
}

}  // namespace detail

// Seeded batch composition over a fixed set of demos.
class FrameSampler {
 public:
  // sampling: "demos" or "frames" (TrainConfig::sampling).
  FrameSampler(const std::vector<Demo>& demos, std::string sampling, std::int64_t batch_size,
               std::int64_t tasks_per_batch, std::uint64_t seed);
  // What step s draws: G = min(tasks_per_batch, instructions, B) groups, one instruction each;
  // group g draws an instruction not drawn yet (weighted by its demos, or its frames) and B/G
  // (demo, start frame) pairs of it, all from one generator seeded by (seed, s), in that order.
  std::vector<BatchDraw> draws_for(std::int64_t s) const;

 private:
  static std::pair<std::size_t, std::int64_t> draw_frame(const std::vector<std::int64_t>& ends, std::mt19937_64& rng);
  std::pair<std::size_t, std::int64_t> draw_start(const std::string& instruction, std::mt19937_64& rng) const;
  const std::string& draw_task(std::mt19937_64& rng) const;

  const std::vector<Demo>* demos_;
  std::string sampling_;
  std::int64_t batch_size_, tasks_per_batch_;
  std::uint64_t seed_;
  std::map<std::string, std::vector<std::size_t>> by_task_;          // instruction -> demo indices
  std::vector<std::int64_t> frames_end_;                              // demo i's frames end at frames_end_[i]
  std::map<std::string, std::vector<std::int64_t>> task_frames_end_;  // same over by_task_[instruction]
};

// AdamW's settings for adamw_update.
struct AdamW {
  double beta1 = 0.9, beta2 = 0.95, eps = 1e-8;
  double weight_decay = 0;   // decoupled (p -= lr wd p), 0: none
  double grad_clip_norm = 0; // global L2 norm of the gradients; <= 0: no clipping
};
// One optimisation step over params (their .grad() from the last backward; undefined grads are
// skipped): global-norm clipping, the moment updates in m, v and the bias-corrected step at
// learning rate lr, `step` being the 0-based count before it. Returns the pre-clipping norm.
double adamw_update(std::vector<std::pair<std::string, at::Tensor>>& params, std::vector<at::Tensor>& m,
                    std::vector<at::Tensor>& v, std::int64_t step, double lr, const AdamW& opt);

// What every training loop (the SmolVLA and Pi0 trainers, the VLM stage) keeps between steps:
// the trained parameters by name, their AdamW moments and the step count; and its
// training_state/ folder: optimizer_state.safetensors (<name>.exp_avg / .exp_avg_sq of every
// trained parameter, metadata "step") and training_step.json {"step", "seed"} (+ "ema_decay"
// when a moving average is kept).
struct OptimizerState {
  std::vector<std::pair<std::string, at::Tensor>> params;
  std::vector<at::Tensor> m, v;  // AdamW moments, zero at the start
  std::int64_t step = 0;         // steps taken

  OptimizerState() = default;
  explicit OptimizerState(std::vector<std::pair<std::string, at::Tensor>> trained);
  // Clears the parameters' gradients, backpropagates `loss`, takes one adamw_update at lr and
  // counts it; returns the pre-clipping gradient norm.
  double apply(const at::Tensor& loss, double lr, const AdamW& opt);
  // The same step from gradients computed elsewhere (unit_gradients; by params' index,
  // undefined = no gradient).
  double apply_gradients(const std::vector<at::Tensor>& grads, double lr, const AdamW& opt);
  // Writes training_state/ (creating the folder).
  void save(const std::filesystem::path& state_dir, std::uint64_t seed) const;
  // Reads the moments and the step back (shapes checked; a parameter without state is named,
  // as when a run froze it; a moving average's decay, recorded in training_step.json, must be
  // this state's: none where none was kept).
  void restore(const std::filesystem::path& state_dir);

  // An exponential moving average (EMA) of the trained parameters, by params' index (empty:
  // none). After the n-th step (n = step after it) ema <- d ema + (1 - d) param with
  // d = min(ema_decay, (1 + n) / (10 + n)), so the weights the average starts from are forgotten
  // early (the usual warm-up of the decay). It spans about min(1 / (1 - ema_decay), (10 + n) / 9)
  // steps: the decay takes over from step (10 ema_decay - 1) / (1 - ema_decay) on, 8991 for 0.999.
  std::vector<at::Tensor> ema;
  double ema_decay = 0;
  // Starts the average at the parameters' current values; decay in (0, 1).
  void enable_ema(double decay);
  // Exchanges the parameters' values with the average's (twice: as before), so a checkpoint
  // can be written from the average.
  void swap_ema();
  // The decay the n-th step uses (see ema).
  static double ema_decay_at(double decay, std::int64_t n);
};

// ---- data parallelism over a batch's units (its groups) ----
// A step's groups are independent until the loss pools them, so each can run its forward and
// backward on its own thread. The result does not depend on the number of threads: unit u's
// output and gradients are the same computation whichever worker runs it, and the per-unit
// gradients are summed in unit order.

// Runs forward(u) for every u in [0, n) on `threads` workers (unit u on worker u % threads; one
// worker = the calling thread, nothing spawned), each with one libtorch intra-op thread and the
// caller's grad mode; the caller's libtorch thread count is the same afterwards. Returns the
// outputs by unit; a worker's exception is rethrown here once every worker has joined.
std::vector<at::Tensor> run_units(std::size_t n, int threads, const std::function<at::Tensor(std::size_t)>& forward);

// The gradients of a loss pooled from unit outputs. outs[u] carries unit u's graph; combine(leaves)
// builds the scalar loss from detached copies of them (so its backward stops there); then each
// unit is backpropagated on its worker with d loss / d outs[u] (torch::autograd::grad into fresh
// tensors: no .grad is written concurrently) and the gradients of `params` summed in unit order
// (undefined where no unit reaches a parameter). Returns the loss and the gradients.
struct UnitGradients {
  at::Tensor loss;
  std::vector<at::Tensor> grads;  // by params' index
};
UnitGradients unit_gradients(const std::vector<at::Tensor>& outs,
                             const std::function<at::Tensor(const std::vector<at::Tensor>& leaves)>& combine,
                             const std::vector<at::Tensor>& params, int threads);

// ---- policy-neutral pieces (SmolVLA and Pi0 trainers) ----

// A camera's preprocessing: uint8 HWC frames (1, h, w, 3) -> (1, 3, side, side) float.
using FramePreprocess = std::function<at::Tensor(const at::Tensor& frames_u8, std::int64_t side)>;
// The group's images (n_g, n_cameras, 3, side, side): per sample, per camera, the frame at the
// sample's start preprocessed, then shifted by up to shifts[camera] pixels (replicate padding,
// two offsets drawn from gen per shifted camera, samples then cameras in order; a camera with
// shift 0 draws nothing, so equal shifts draw what one shift for all cameras drew).
// shifts: one per camera (camera_shifts).
at::Tensor group_images(const std::vector<Demo>& demos, const BatchDraw& draw, std::int64_t n_cameras, std::int64_t side,
                        const FramePreprocess& preprocess, const std::vector<std::int64_t>& shifts, at::Generator& gen);
// The raw states (n_g, state_dim) at the group's start frames.
at::Tensor group_states(const std::vector<Demo>& demos, const BatchDraw& draw, std::int64_t state_dim);
// Adds N(0, sd^2) drawn from gen to the first state_dim columns of normalised states (n_g, >= state_dim)
// in place (the zero padding beyond stays zero); sd <= 0 draws nothing.
void add_state_noise(at::Tensor& state, std::int64_t state_dim, double sd, at::Generator& gen);

// A group's action chunks: actions (n_g, H, A) = the next min(H, T - t0) actions from each
// sample's start normalised by `normalize` ((n, action_dim) -> (n, action_dim)) in the first
// action_dim columns, zero elsewhere; valid (n_g, H, 1) 1 on the steps that exist.
struct ActionChunks {
  at::Tensor actions, valid;
};
ActionChunks group_action_chunks(const std::vector<Demo>& demos, const BatchDraw& draw, std::int64_t H, std::int64_t A,
                                 std::int64_t action_dim, const std::function<at::Tensor(const at::Tensor&)>& normalize);

// The flow-matching error shared by the trainers (flow_matching_error in train.h is SmolVLA's
// use of it): actions (B, H, A) and valid (B, H, 1) tiled M times (copy m of sample i at row
// m B + i), noise (M B, H, A) then u (M B) drawn from gen, t = u^(1/1.5) * 0.999 + 0.001
// (Beta(1.5, 1)), x_t = t noise + (1 - t) a, target noise - a; velocity(x_t, t) is the
// policy's (M B, H, A) prediction. Returns sum_{valid steps} sum_d w_d (v - target)_d^2 and
// the number of valid steps.
using VelocityFn = std::function<at::Tensor(const at::Tensor& x_t, const at::Tensor& t)>;
FlowError flow_matching_terms(const at::Tensor& actions, const at::Tensor& valid, std::int64_t flow_samples,
                              at::Generator& gen, const at::Tensor& dim_weights, const VelocityFn& velocity);
// The same in two parts, so that a step can draw every group's noise and times in order
// before its groups run in parallel: draw_flow draws the tiled batch's noise (M B, H, A), then
// u (M B), from gen and returns noise and t; the second overload evaluates the error on them.
struct FlowDraw {
  at::Tensor noise, t;
};
FlowDraw draw_flow(const at::Tensor& actions, std::int64_t flow_samples, at::Generator& gen);
FlowError flow_matching_terms(const at::Tensor& actions, const at::Tensor& valid, std::int64_t flow_samples,
                              const FlowDraw& draw, const at::Tensor& dim_weights, const VelocityFn& velocity);

// MEAN_STD statistics of the demos' states under state_key and actions under action_key
// (a component constant over the demos gets std 1).
Normalizer fit_mean_std(const std::vector<Demo>& demos, const std::string& state_key, const std::string& action_key);

// Points DIR/checkpoints/last at the step folder `name` (a relative symlink).
void point_last_at(const std::string& dir, const std::string& name);

// The loop both training jobs run (smolvla/train.cpp): a resumed run's loss.jsonl trimmed to
// its checkpoint, steps until cfg.steps, a {"step", "loss", "lr", "grad_norm", "seconds"} line
// every log_every steps (and the last), save() every save_every steps and at the end (also
// when a finished run is resumed again), a non-finite loss an error naming the step, a finished
// resumed run's last logged step returned, and out_dir/loss.png drawn when gnuplot is installed.
struct TrainLoop {
  std::function<TrainStep()> step;
  std::function<std::int64_t()> steps_done;
  std::function<void()> save;
};
TrainStep run_training_loop(const std::string& out_dir, const TrainConfig& cfg, bool resume, const TrainLoop& loop,
                            const std::function<void(std::int64_t, std::int64_t, double)>& progress);
// The TrainConfig part of train_config.json (LeRobot's fields: seed, steps, batch_size,
// log / save cadence, optimizer, scheduler; this trainer's augmentation, tasks_per_batch,
// sampling, flow_samples, padding_loss), shared by the SmolVLA and Pi0 jobs.
nlohmann::json train_config_fields(const TrainConfig& t);
// Writes model_dir/train_config.json (the job's settings); throws naming the file.
void write_train_config(const std::filesystem::path& model_dir, const std::string& config_text);

// Throws "<who>: demo i has ..." when a demo has fewer than n_cameras cameras or another
// state or action dimension than the policy (both trainers' check before any work).
void check_demos_fit(const std::vector<Demo>& demos, std::int64_t n_cameras, std::int64_t state_dim,
                     std::int64_t action_dim, const std::string& who);

// The tokens of every instruction of the demos, for the policy's language input.
std::map<std::string, TokenizedText> encode_instructions(const Tokenizer& tokenizer, const std::vector<Demo>& demos,
                                                         std::int64_t max_length);

// The prefix inputs of one group: per sample its cameras' frames (random shift of up to
// shifts[camera], as group_images), its normalised
// state (+ N(0, state_noise^2) on the policy's own components, drawn after the frames), and
// the group's tokens.
PrefixInputs frame_inputs(SmolVLA& policy, const std::vector<Demo>& demos, const BatchDraw& draw,
                          const TokenizedText& tokens, const std::vector<std::int64_t>& shifts, double state_noise,
                          at::Generator& gen);

}  // namespace smolvla
}  // namespace guard
