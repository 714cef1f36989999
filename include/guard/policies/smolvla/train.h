// Flow-matching training of a SmolVLA policy on HDF5 demonstrations
// (the simulation area's robomimic/LIBERO layout), with AdamW, linear warm-up
// + cosine decay, gradient clipping, random-shift image augmentation, seeded
// batches/noise/times (so a resumed run continues exactly), LeRobot-layout
// checkpoints and a JSON-lines loss log.
//
// Loss (LeRobot/openpi): t ~ Beta(1.5, 1) * 0.999 + 0.001, x_t = t noise +
// (1 - t) a, target u = noise - a, squared error over the action dimensions
// (padding_loss: real and zero-padded dims) of the non-padded chunk steps, over flow_samples (t, noise) draws
// per sample sharing the sample's prefix cache. A batch is drawn as tasks_per_batch
// groups of one instruction each (one forward per group, so each forward's
// language padding mask and cache labels are shared); the loss is the mean over
// the whole batch.
//
// Output folder:
//   DIR/loss.jsonl                               {"step", "loss", "lr", "grad_norm", "seconds"} per logged step
//   DIR/loss.png                                 gnuplot plot of loss.jsonl (when gnuplot is installed)
//   DIR/checkpoints/<step>/pretrained_model/     LeRobot layout + tokenizer.json (load_smolvla reads it)
//                                                + train_config.json (the job's settings, train_config_json)
//   DIR/checkpoints/<step>/training_state/       optimizer_state.safetensors, training_step.json;
//                                                with ema_decay > 0 also raw_model/ (the optimised weights,
//                                                while pretrained_model/ holds their moving average)
//   DIR/checkpoints/last                         symlink to the newest step folder
#pragma once

#include <ATen/core/Generator.h>

#include <cstdint>
#include <functional>
#include <memory>
#include <string>
#include <vector>

#include "guard/policies/smolvla/policy.h"
#include "guard/policies/smolvla/tokenizer.h"

namespace guard {
namespace smolvla {

// One demonstration in memory.
struct Demo {
  std::string instruction;
  std::int64_t steps = 0, height = 0, width = 0;  // T, frame size
  std::vector<std::vector<std::uint8_t>> cameras;  // per camera (T, height, width, 3)
  std::vector<float> state;                        // (T, state_dim)
  std::vector<float> actions;                      // (T, action_dim)
  std::int64_t state_dim = 0, action_dim = 0;
  std::vector<float> grounding;                    // (T, grounding_dim) obs/grounding, the VLM stage's targets; empty when absent
  std::int64_t grounding_dim = 0;
};

// Reads every complete data/demo_<i> group of a demonstration file (cameras
// obs/agentview_rgb then obs/eye_in_hand_rgb when present, obs/robot_state,
// actions, obs/grounding when present, attribute "instruction"); throws naming
// the file, group and field.
std::vector<Demo> load_demos(const std::string& path);

// Keeps the first n components of every demo's state (the policy's
// observation.state; the tabletop layout puts positions before velocities).
// Throws when a demo has fewer than n.
void keep_state_dims(std::vector<Demo>& demos, std::int64_t n);

// MEAN_STD statistics of the demos' states and actions under config's keys.
Normalizer fit_normalizer(const std::vector<Demo>& demos, const SmolVLAConfig& config);

// Training hyper-parameters (defaults follow LeRobot's SmolVLA recipe, scaled to short runs).
struct TrainConfig {
  std::int64_t steps = 2000;          // optimisation steps
  std::int64_t batch_size = 8;
  double lr = 1e-4;                   // peak learning rate
  double beta1 = 0.9, beta2 = 0.95;   // AdamW betas
  double adam_eps = 1e-8;
  double weight_decay = 1e-10;
  double grad_clip_norm = 10.0;       // global L2 norm; <= 0 disables
  std::int64_t warmup_steps = 100;    // linear warm-up from lr / (warmup + 1)
  std::int64_t decay_steps = 0;       // cosine decay length (0: = steps)
  double decay_lr = 2.5e-6;           // floor of the cosine decay
  std::int64_t shift_pixels = 4;      // random-shift augmentation in model pixels (0: off)
  // Per camera, in the config's camera order, the shift that camera gets instead of
  // shift_pixels (empty: shift_pixels for every camera). A wrist camera's frame is the hand's
  // own frame: shifting it moves where "centred under the fingers" is by up to the shift, about
  // 1 cm at the approach height of the tabletop scenes, which the actions do not follow. (Measured
  // on tabletop-goal: leaving the wrist camera unshifted did far worse; docs/policies.md.)
  std::vector<std::int64_t> camera_shift_pixels;
  // Std of Gaussian noise added to the normalised state of every training sample (0: off), so
  // the policy cannot steer by its own proprioception alone and has to look (the copycat problem
  // of behaviour cloning). Inference always sees the clean state.
  double state_noise = 0;
  // Instructions per batch: the batch is split into this many groups, one task each
  // (the prefix shares one language mask per forward), so a step's gradient mixes
  // tasks. 1 = every batch from one task.
  std::int64_t tasks_per_batch = 1;
  // Worker threads of a step: its groups run their forward and backward in parallel, one
  // libtorch thread each, and their gradients are summed in group order, so the result does
  // not depend on the count (1 = the calling thread; a single-group batch gains nothing).
  int threads = 1;
  // How a batch's (demo, start frame) pairs are drawn. "demos": a task weighted by its number
  // of demos, then a demo of it and a start frame uniformly (every task equally often when they
  // have equally many demos, whatever their length). "frames": every frame of the dataset
  // equally likely, as LeRobot's data loader shuffles frames, so a 140-step two-step task is
  // trained on five times as often as a 29-step one.
  std::string sampling = "demos";
  // Flow-matching (time, noise) draws per sample: the prefix (vision tower and VLM
  // layers, most of a step's work) is encoded once per sample and the action expert
  // run on M noised copies of its chunk against that one cache, so a step sees
  // batch_size x M flow targets for about the price of batch_size (1 = one draw).
  std::int64_t flow_samples = 1;
  // Which action dimensions the loss covers. The chunk is zero-padded from action_dim to
  // max_action_dim; the expert sees (and at inference denoises) the padding too.
  //   "balanced": mean error of the real dims + mean error of the padded dims, each group
  //               weighted 1, so the padding is trained toward its zero target without
  //               outweighing the action (default);
  //   "all":      mean over every dim, LeRobot's and openpi's loss (the real dims get
  //               action_dim / max_action_dim of the weight: 4 of 32 here);
  //   "none":     the real dims only (the padding is never trained; policies before this option).
  std::string padding_loss = "balanced";
  // Which parameters stay fixed (LeRobot's SmolVLA switches):
  //   "none":   every parameter trains (the tabletop policy's recipe);
  //   "vision": the vision tower (freeze_vision_encoder; the connector and text layers train);
  //   "vlm":    vision tower, connector and text layers (train_expert_only, LeRobot's default):
  //             only state_proj and the action expert train, so a prefix learned by the VLM
  //             stage keeps what it learned. Frozen parameters get no gradient and no moments.
  std::string freeze = "none";
  // Decay of an exponential moving average of the trained weights (0: none). With one, a
  // checkpoint's pretrained_model/ holds the average (what deploys) and training_state/raw_model/
  // the optimised weights themselves (a pretrained_model folder too, what a resumed run continues
  // from). The decay warms up as (1 + n) / (10 + n) and reaches 0.999 at step 8991
  // (OptimizerState::ema): shorter runs average over about (10 + n) / 9 steps whatever the decay.
  double ema_decay = 0;
  std::uint64_t seed = 0;             // batches, noise, times, augmentation
  std::int64_t log_every = 10;        // loss.jsonl cadence
  std::int64_t save_every = 0;        // checkpoint cadence (0: only at the end)

  // Every problem with the values (empty when valid).
  std::vector<std::string> problems() const;
  // The learning rate at optimisation step `step` (0-based).
  double lr_at(std::int64_t step) const;
};

// The shift of each of n_cameras cameras: per_camera where given (one value per camera, each
// >= 0), else shift_pixels for all. Throws std::invalid_argument naming camera_shift_pixels when
// per_camera has another length or a negative value.
std::vector<std::int64_t> camera_shifts(std::int64_t shift_pixels, const std::vector<std::int64_t>& per_camera,
                                        std::int64_t n_cameras);

// Hyper-parameters of the VLM stage (vlm_stage.h).
struct VlmStageConfig {
  std::int64_t steps = 0;            // optimisation steps (0: no stage)
  std::int64_t batch_size = 16;
  double lr = 1e-3;                  // peak learning rate (AdamW, betas 0.9 / 0.95, eps 1e-8)
  std::int64_t warmup_steps = 50;    // linear warm-up, then cosine decay to lr / 10 at `steps`
  double grad_clip_norm = 10.0;      // global L2 norm; <= 0 disables
  std::int64_t shift_pixels = 0;     // random-shift augmentation (as TrainConfig)
  std::vector<std::int64_t> camera_shift_pixels;  // per camera (as TrainConfig)
  std::int64_t tasks_per_batch = 4;  // instructions per batch (as TrainConfig)
  int threads = 1;                   // worker threads over the batch's groups (as TrainConfig)
  std::uint64_t seed = 0;            // batches, augmentation and the head's initial weights
  std::int64_t log_every = 10;
  // What the head reads, masked-mean over the real language positions:
  //   "cache_values": the last layer's cached values (heads concatenated, H_kv x D), what the
  //                   action expert's last layer attends to, so what the stage teaches is in
  //                   the cache the expert reads (default);
  //   "hidden":       the final text norm of the last layer's output (the runs before this
  //                   option): computed by the last layer's attention, which no expert layer sees.
  std::string head_input = "cache_values";
  // Probability that a batch group's instruction has its colour words renamed by a uniform
  // permutation (vlm_stage.h, "The colour swap"), with the rows' named cube renamed to match.
  // 0: the rows as recorded. Needs the cube columns of sim/grounding.h.
  double colour_swap = 0.0;
  // Weight of the position term L_xy in the stage's loss (vlm_stage.h).
  double xy_weight = 1.0;
  // Weight of the offset term L_off (vlm_stage.h): where the target and the place are from the
  // gripper. 0: no offset outputs, the stage as before.
  double offset_weight = 0.0;
  // Instructions never renamed (tasks that move two named cubes: their current sub-goal would
  // not follow the renaming) and renamings never produced (held-out tasks' wordings: they stay
  // unseen). The command line fills both from the simulator's task table
  // (sim::multi_object_wordings, sim::held_out_wordings); the policy library does not read it.
  std::vector<std::string> swap_never_from, swap_never_to;

  // Every problem with the values (empty when valid).
  std::vector<std::string> problems() const;
  // The learning rate at optimisation step `step` (0-based).
  double lr_at(std::int64_t step) const;
};

// The flow-matching error of one batch (the trainer's loss is err_sum / valid_sum
// over a step's groups): `actions` (B, H, max_action_dim) normalised and zero-padded,
// `valid` (B, H, 1) 1 where a step exists, `dim_weights` (max_action_dim) the weight of
// each dimension's squared error (padding_weights). The prefix is encoded once; its cache
// serves flow_samples tiled copies of the batch (copy m of sample i at row m B + i),
// with noise (M B, H, A) and then u (M B) drawn from gen, t = u^(1/1.5) * 0.999 +
// 0.001 (Beta(1.5, 1)), x_t = t noise + (1 - t) a, target noise - a. Returns the
// weighted squared error sum_{valid steps} sum_d w_d e_d^2 and the number of valid steps.
struct FlowError {
  at::Tensor err_sum, valid_sum;
  // Pools another group's sums into these (the first one added is taken as it is).
  void add(const FlowError& group);
  // err_sum / max(valid_sum, 1): the mean over every valid (sample, step) of the pooled groups.
  at::Tensor mean() const;
};
FlowError flow_matching_error(SmolVLA& policy, const PrefixInputs& inputs, const at::Tensor& actions,
                              const at::Tensor& valid, std::int64_t flow_samples, at::Generator& gen,
                              const at::Tensor& dim_weights);
// Per-dimension weights (max_action_dim) of a padding_loss mode: "balanced" 1/a on the a real
// dims and 1/(A - a) on the padding, "all" 1/A everywhere, "none" 1/a on the real dims and 0.
// Throws on an unknown mode.
at::Tensor padding_weights(std::int64_t action_dim, std::int64_t max_action_dim, const std::string& mode);

// Whether parameter `name` (a SmolVLA checkpoint key) is held fixed under freeze mode `mode`
// (TrainConfig::freeze). Throws on an unknown mode.
bool frozen_under(const std::string& name, const std::string& mode);

// One optimisation step's record.
struct TrainStep {
  std::int64_t step = 0;   // 1-based count after the step
  double loss = 0, lr = 0, grad_norm = 0;
};

// One group of a training batch: its instruction and (demo index, start frame) per sample.
struct BatchDraw {
  std::string instruction;
  std::vector<std::pair<std::size_t, std::int64_t>> samples;
};

// The trainer: fixed policy, data and config; per-run state = step count and AdamW moments.
class Trainer {
 public:
  // Takes ownership of nothing; policy, tokenizer and demos must outlive the trainer.
  // Throws when the config is invalid or the demos do not fit the policy.
  Trainer(SmolVLA& policy, const Tokenizer& tokenizer, const std::vector<Demo>& demos, const TrainConfig& config);
  ~Trainer();

  // One optimisation step (deterministic given seed and step count).
  TrainStep step();
  // Steps done so far.
  std::int64_t steps_done() const;
  // Flow-matching loss of the batch step `step` would draw, without updating (for tests and logs).
  double loss_of_step(std::int64_t step);
  // The composition of that batch: (instruction, samples) per group, in draw order.
  std::vector<std::pair<std::string, std::int64_t>> batch_tasks(std::int64_t step) const;
  // Which (demo, start frame) pairs that batch holds, per group in draw order (no tensor is built).
  std::vector<BatchDraw> batch_draws(std::int64_t step) const;
  // Writes DIR/checkpoints/<step>/{pretrained_model,training_state} and points "last" at it; returns the step folder.
  std::string save_checkpoint(const std::string& dir);
  // Restores the step count, AdamW moments and weights from a step folder (or DIR/checkpoints/last).
  void resume(const std::string& step_dir);

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

// Vision-tower sizes that replace a named config's (0: keep the config's value).
struct VisionSize {
  std::int64_t width = 0;         // ViT width; its MLP is 2x, one head per 32 channels (at least 2)
  std::int64_t n_layers = 0;      // ViT layers
  std::int64_t scale_factor = 0;  // pixel-shuffle factor (1: one image token per patch)
};

// VLM text sizes that replace a named config's (0: keep the config's value). The action
// expert follows, as in SmolVLA: width 0.75 x the text width (MLP 2x), the text's head
// counts (one query head per 32 channels, half as many KV heads) and as many layers.
struct TextSize {
  std::int64_t width = 0;     // text width, a multiple of 64
  std::int64_t n_layers = 0;  // kept VLM layers = expert layers
};

// The whole job behind `guard train-policy`: loads demos, builds (or resumes)
// the policy and its WordLevel tokenizer, trains, logs, checkpoints, plots.
struct TrainJob {
  std::string demos_path;
  // More demonstration files for the action training only (for example takeover
  // demonstrations, rollout/takeover.h, whose first frame is not a reset): appended to the
  // demos after the normaliser is fitted and after the VLM stage, which see demos_path alone.
  std::vector<std::string> extra_demos_paths;
  std::string out_dir;
  std::string config_name = "small";  // "small" | "tiny"
  VisionSize vision;                  // optional overrides of the config's vision tower
  TextSize text;                      // optional overrides of the config's VLM text part and expert
  std::int64_t state_dims = 0;        // first components of obs/robot_state the policy sees (0: all)
  TrainConfig train;
  bool resume = false;                // continue from out_dir/checkpoints/last
  // Start from the weights and tokenizer of a pretrained_model folder (for example a finished
  // VLM stage, out_dir/vlm_stage/pretrained_model) instead of fresh ones: step 0, fresh
  // optimizer state, the normaliser fitted on these demos, the folder's state dims.
  // config_name, vision, text, tokenizer and bpe_vocab are then the folder's, not the job's.
  std::string init_from;
  // The tokenizer built from the demos' instructions: "word" (WordLevel over their words, the
  // tabletop policy's) or "bpe" (byte-level BPE trained on the distinct instructions, so a
  // paraphrase shares pieces and an unseen word is spelled in pieces, never unknown).
  std::string tokenizer = "word";
  std::int64_t bpe_vocab = 512;       // BPE vocabulary size (specials + 256 bytes + merges), when tokenizer = "bpe"
  // The VLM stage before action training (vlm_stage.h; steps 0: none). Needs obs/grounding in
  // the demos. Skipped on resume (the checkpoint holds the prefix it trained). Writes
  // out_dir/vlm_stage.jsonl (every log_every steps: loss, parts, colour accuracy, target error)
  // and the policy after the stage to out_dir/vlm_stage/pretrained_model (init_from reads it).
  VlmStageConfig vlm;
};
// Keeps the lines of a loss.jsonl with step <= steps_done (a resumed run repeats the later
// ones) and returns the last kept line's "seconds" (0 when none or no file).
double trim_loss_log(const std::string& path, std::int64_t steps_done);

// The job's settings laid out as LeRobot's train_config.json (dataset, policy, optimizer,
// scheduler, steps, batch_size, seed, log / save cadence, plus this trainer's augmentation,
// tasks_per_batch, flow_samples and resume): run_train_job writes it into every checkpoint's
// pretrained_model folder, so a checkpoint says how it was made.
std::string train_config_json(const TrainJob& job);

struct VlmStageStep;         // vlm_stage.h
struct VlmStageFirstFrames;  // vlm_stage.h

// What a job's VLM stage reports while it runs (both may be empty: the stage is then silent
// apart from its log file, OUT/vlm_stage.jsonl): each logged step with the stage's total
// steps, and the first-frame check at its end.
struct VlmStageReport {
  std::function<void(const VlmStageStep&, std::int64_t total)> step;
  std::function<void(const VlmStageFirstFrames&)> first_frames;
};

// Runs a job; progress(step, total, loss) is called after every action-training step.
TrainStep run_train_job(const TrainJob& job,
                        const std::function<void(std::int64_t, std::int64_t, double)>& progress = {},
                        const VlmStageReport& stage_report = {});

// The named policy configs for training ("small", "tiny"), sized to the demos
// (cameras, frame size, state and action dims) and the vocabulary.
SmolVLAConfig training_config(const std::string& name, const std::vector<Demo>& demos, std::int64_t vocab_size,
                              const VisionSize& vision = {}, const TextSize& text = {});

}  // namespace smolvla
}  // namespace guard
