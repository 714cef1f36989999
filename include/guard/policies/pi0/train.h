// Flow-matching training of a Pi0 policy on the HDF5 demonstrations the SmolVLA trainer reads
// (smolvla::load_demos), behind `guard train-policy --arch pi0`.
//
// What it shares with the SmolVLA trainer (smolvla/train.h, src/policies/smolvla/train_batch.h):
// the hyper-parameters (smolvla::TrainConfig: AdamW, the warm-up + cosine schedule lr_at, gradient
// clipping, shift augmentation, state noise, tasks_per_batch, sampling, flow_samples,
// padding_loss), the seeded batches (FrameSampler; the per-step generators seeded by the same
// mixes of seed and step), the action chunks and valid mask, the loss (flow_matching_terms:
// t ~ Beta(1.5, 1) * 0.999 + 0.001, x_t = t noise + (1 - t) a, target noise - a, the
// padding_weights of padding_loss over the non-padded chunk steps), the MEAN_STD normaliser
// (fit_mean_std), AdamW (adamw_update), the training-state files and the loss log. What is
// Pi0's own: the images (pi0/preprocess.h: [-1, 1], aspect-kept resize with -1 padding), the
// language tokens (Pi0Tokenizer over a sentencepiece model trained on the demos' distinct
// instructions), the state in the expert's suffix (normalised, zero-padded to max_state_dim),
// and the LeRobot pi0 checkpoint folder (save_pi0, with tokenizer.model in it, so
// find_pi0_tokenizer, load_pi0 and rollout::load_loop_policy read it). TrainConfig::freeze must
// be "none" (SmolVLA's switches name SmolVLA's parts).
//
// Output folder (as the SmolVLA job's):
//   DIR/loss.jsonl                              {"step", "loss", "lr", "grad_norm", "seconds"} per logged step
//   DIR/tokenizer/spm.model                     the sentencepiece model the job trained
//   DIR/checkpoints/<step>/pretrained_model/    LeRobot pi0 layout + tokenizer.model + train_config.json
//   DIR/checkpoints/<step>/training_state/      optimizer_state.safetensors, training_step.json
//   DIR/checkpoints/last                        symlink to the newest step folder
#pragma once

#include <ATen/core/Generator.h>
#include <ATen/core/Tensor.h>

#include <cstdint>
#include <functional>
#include <memory>
#include <string>
#include <vector>

#include "guard/policies/pi0/policy.h"
#include "guard/policies/pi0/tokenizer.h"
#include "guard/policies/smolvla/train.h"

namespace guard {
namespace pi0 {

using smolvla::Demo;

// Trains a sentencepiece model on the distinct instructions (each once, sorted) as the Pi0
// tokenizer expects it ("\n" one user-defined piece, identity normalisation, no dummy prefix;
// pad 0, unk 1, bos 2, eos 3; vocab_size an upper bound, the trainer may keep fewer) and
// returns the path of DIR/spm.model. model_type "bpe" (default) merges recurring pairs up to
// the bound, so the tabletop's words become single pieces; "unigram" (PaliGemma's type) keeps
// little more than characters on a corpus this small (45 pieces, 44 tokens for the longest
// tabletop instruction).
std::string train_instruction_tokenizer(const std::vector<std::string>& instructions, const std::string& dir,
                                        std::int64_t vocab_size = 128, const std::string& model_type = "bpe");

// The named training configs ("small", "tiny") sized to the demos (cameras, state and action
// dims) and the tokenizer (vocabulary; tokenizer_max_length at least the longest instruction's
// [<bos>] + pieces + "\n", never below the config's own).
//   small: SigLIP 64 px / patch 16 (16 tokens per camera, as many as SmolVLA small passes on after its
//          pixel shuffle), width 64, 2 layers; Gemma prefix width 128,
//          4 layers, 4 heads of 32, 1 KV head, MLP 256; expert width 96, MLP 192; chunk 10, 8 executed,
//          10 Euler steps; state / action padded to 32.
//   tiny:  Pi0Config::tiny() (16 px, patch 8, widths 32 / 24, 2 layers), chunk 5.
Pi0Config training_config(const std::string& name, const std::vector<Demo>& demos, const Pi0Tokenizer& tokenizer);

// MEAN_STD statistics of the demos' states and actions under config's keys (smolvla::fit_mean_std).
Normalizer fit_normalizer(const std::vector<Demo>& demos, const Pi0Config& config);

// The flow-matching error of one batch, the SmolVLA trainer's loss on Pi0: inputs the prefix
// inputs (B rows), state (B, max_state_dim) normalised and padded, actions (B, H, A)
// normalised and zero-padded, valid (B, H, 1), dim_weights (A) (smolvla::padding_weights).
// The prefix is encoded once; its cache and the state serve flow_samples tiled copies (copy m
// of sample i at row m B + i); the draws from gen and the returned sums are
// smolvla::flow_matching_error's.
smolvla::FlowError flow_matching_error(Pi0& policy, const Pi0Inputs& inputs, const at::Tensor& state,
                                       const at::Tensor& actions, const at::Tensor& valid, std::int64_t flow_samples,
                                       at::Generator& gen, const at::Tensor& dim_weights);

// One group of a step's batch as the trainer builds it.
struct Pi0Batch {
  std::string instruction;
  Pi0Inputs inputs;   // images (n_g, C, 3, S, S) in [-1, 1], the group's tokens
  at::Tensor state;   // (n_g, max_state_dim) normalised (+ state noise), zero-padded
  at::Tensor actions; // (n_g, H, A) normalised, zero-padded
  at::Tensor valid;   // (n_g, H, 1)
};

// The trainer: fixed policy, tokenizer, data and config; per-run state = step count and AdamW moments.
class Pi0Trainer {
 public:
  // policy, tokenizer and demos must outlive the trainer. Throws when the config is invalid
  // (freeze other than "none" included) or the demos do not fit the policy.
  Pi0Trainer(Pi0& policy, const Pi0Tokenizer& tokenizer, const std::vector<Demo>& demos, const smolvla::TrainConfig& config);
  ~Pi0Trainer();

  // One optimisation step (deterministic given seed and step count).
  smolvla::TrainStep step();
  std::int64_t steps_done() const;
  // The loss of the batch step `step` would draw, without updating.
  double loss_of_step(std::int64_t step);
  // The (demo, start frame) pairs of that batch per group (FrameSampler::draws_for).
  std::vector<smolvla::BatchDraw> batch_draws(std::int64_t step) const;
  // The groups of that batch, built as step() builds them (images, tokens, state, chunks).
  std::vector<Pi0Batch> batch(std::int64_t step) const;
  // Writes DIR/checkpoints/<step>/{pretrained_model (save_pi0 + tokenizer_model as
  // tokenizer.model), training_state} and points "last" at it; returns the step folder.
  std::string save_checkpoint(const std::string& dir, const std::string& tokenizer_model);
  // Restores weights, step count and AdamW moments from a step folder.
  void resume(const std::string& step_dir);

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

// The whole job behind `guard train-policy --arch pi0`.
struct Pi0TrainJob {
  std::string demos_path;
  std::string out_dir;
  std::string config_name = "small";  // "small" | "tiny"
  std::int64_t state_dims = 0;        // first components of obs/robot_state the policy sees (0: all)
  std::int64_t spm_vocab = 128;       // sentencepiece vocabulary bound (train_instruction_tokenizer)
  smolvla::TrainConfig train;
  bool resume = false;                // continue from out_dir/checkpoints/last
};

// LeRobot-style train_config.json of a job (dataset, policy type "pi0" and its sizes, optimizer,
// scheduler, steps, batch, seed, cadences, augmentation, sampling, flow_samples, padding_loss, tokenizer).
std::string train_config_json(const Pi0TrainJob& job, const Pi0Config& config);

// Runs a job: loads the demos, trains the tokenizer and builds the policy (or resumes both
// from out_dir/checkpoints/last), fits the normaliser, trains, logs, checkpoints.
// progress(step, total, loss) after every step.
smolvla::TrainStep run_train_job(const Pi0TrainJob& job,
                                 const std::function<void(std::int64_t, std::int64_t, double)>& progress = {});

}  // namespace pi0
}  // namespace guard
