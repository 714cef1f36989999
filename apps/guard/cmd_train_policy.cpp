// guard train-policy --demos FILE --config small --out DIR: trains a SmolVLA
// policy (or with --arch pi0 a Pi0 policy, pi0/train.h) by flow matching on
// HDF5 demonstrations and writes LeRobot-layout checkpoints, a JSON-lines loss
// log and (SmolVLA) a loss plot (see docs/policies.md, docs/pi0.md).
#include <ATen/Parallel.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <memory>
#include <string>

#include "command.h"
#include "guard/policies/pi0/train.h"
#include "guard/policies/smolvla/train.h"
#include "guard/policies/smolvla/vlm_stage.h"
#include "guard/sim/tasks.h"

namespace {

struct Options {
  guard::smolvla::TrainJob job;
  std::string arch = "smolvla";
  std::int64_t spm_vocab = 128;
  int threads = 1;
  bool quiet = false;
  // The options given on the command line that only one architecture takes (name, given).
  std::vector<std::pair<std::string, CLI::Option*>> smolvla_only, pi0_only;
};

void run(const Options& o) {
  // SmolVLA: --threads workers over the batch's groups, one libtorch thread each (the groups'
  // small forwards gain nothing from intra-op threads); Pi0: libtorch's intra-op threads.
  if (o.arch == "pi0") {
    if (o.threads > 0) at::set_num_threads(o.threads);
  } else {
    at::set_num_threads(1);
  }
  // an option the chosen architecture does not take is refused, not ignored
  for (const auto& [name, opt] : o.arch == "pi0" ? o.smolvla_only : o.pi0_only)
    if (opt->count() > 0)
      throw std::invalid_argument("train-policy: " + name + " applies to --arch " + (o.arch == "pi0" ? "smolvla" : "pi0") +
                                  " only, not to --arch " + o.arch);
  if (o.arch == "pi0" && o.job.train.freeze != "none")
    throw std::invalid_argument("train-policy: --freeze " + o.job.train.freeze +
                                " applies to --arch smolvla only (Pi0 trains every parameter)");
  const auto problems = o.job.train.problems();
  if (!problems.empty()) throw std::invalid_argument(problems[0]);
  const auto vlm_problems = o.job.vlm.problems();
  if (!vlm_problems.empty()) throw std::invalid_argument(vlm_problems[0]);
  const auto t0 = std::chrono::steady_clock::now();
  auto progress = [&](std::int64_t step, std::int64_t total, double loss) {
    if (o.quiet) return;
    const double secs = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    const int width = 30;
    const int filled = static_cast<int>(width * step / std::max<std::int64_t>(1, total));
    std::string bar(filled, '#');
    bar.resize(width, '.');
    std::fprintf(stderr, "\r[%s] %lld/%lld loss %.4f  %.1f s", bar.c_str(), static_cast<long long>(step),
                 static_cast<long long>(total), loss, secs);
    if (step == total) std::fprintf(stderr, "\n");
  };
  if (o.arch == "pi0") {
    guard::pi0::Pi0TrainJob job;
    job.demos_path = o.job.demos_path;
    job.out_dir = o.job.out_dir;
    job.config_name = o.job.config_name;
    job.state_dims = o.job.state_dims;
    job.spm_vocab = o.spm_vocab;
    job.train = o.job.train;
    job.resume = o.job.resume;
    const auto last = guard::pi0::run_train_job(job, progress);
    std::printf("{\"arch\": \"pi0\", \"out\": \"%s\", \"steps\": %lld, \"final_loss\": %.6g, \"checkpoint\": \"%s/checkpoints/last/pretrained_model\"}\n",
                o.job.out_dir.c_str(), static_cast<long long>(last.step), last.loss, o.job.out_dir.c_str());
    return;
  }
  guard::smolvla::TrainJob job = o.job;
  job.vlm.seed = job.train.seed;                  // one --seed for both stages
  job.vlm.shift_pixels = job.train.shift_pixels;  // and one augmentation
  job.vlm.camera_shift_pixels = job.train.camera_shift_pixels;
  job.train.threads = job.vlm.threads = std::max(1, o.threads);
  // what the VLM stage's colour swap leaves alone, from the task table (the policy library does not read it)
  job.vlm.swap_never_to = guard::sim::held_out_wordings();
  job.vlm.swap_never_from = guard::sim::multi_object_wordings();
  guard::smolvla::VlmStageReport stage_report;
  stage_report.step = [&](const guard::smolvla::VlmStageStep& r, std::int64_t total) {
    if (o.quiet) return;
    std::fprintf(stderr, "\rvlm stage %lld/%lld loss %.4f colour acc %.2f target err %.3f m   ", static_cast<long long>(r.step),
                 static_cast<long long>(total), r.loss, r.colour_accuracy, r.target_error_m);
    if (r.step == total) std::fprintf(stderr, "\n");
  };
  stage_report.first_frames = [](const guard::smolvla::VlmStageFirstFrames& ff) {  // a result: printed even with --quiet
    std::fprintf(stderr, "vlm stage, first frames (%lld): target error %.3f m (the cubes' centroid: %.3f m), colour accuracy %.2f\n",
                 static_cast<long long>(ff.frames), ff.target_error_m, ff.centroid_error_m, ff.colour_accuracy);
    if (std::isfinite(ff.centroid_error_m) && !guard::smolvla::first_frames_localise(ff))  // NaN: no cube columns, no verdict
      std::fprintf(stderr,
                   "vlm stage: warning: the head did not find the named cube on the first frames (target error above %.1f x "
                   "the centroid's); the action stage may not learn where to go. Another --seed or more --vlm-steps "
                   "(docs/policies.md, \"Twice the demonstrations, and a second seed\")\n",
                   guard::smolvla::kFirstFramesLocalisedRatio);
  };
  const auto last = guard::smolvla::run_train_job(job, progress, stage_report);
  std::printf("{\"out\": \"%s\", \"steps\": %lld, \"final_loss\": %.6g, \"checkpoint\": \"%s/checkpoints/last/pretrained_model\"}\n",
              o.job.out_dir.c_str(), static_cast<long long>(last.step), last.loss, o.job.out_dir.c_str());
}

void setup(CLI::App& root) {
  auto o = std::make_shared<Options>();
  // options one architecture does not take: run() refuses them when given with the other
  const auto smolvla_only = [o](const std::string& name, CLI::Option* opt) { o->smolvla_only.emplace_back(name, opt); };
  const auto pi0_only = [o](const std::string& name, CLI::Option* opt) { o->pi0_only.emplace_back(name, opt); };
  auto* cmd = root.add_subcommand("train-policy", "Train a SmolVLA or Pi0 policy by flow matching on HDF5 demonstrations");
  cmd->add_option("--arch", o->arch, "Policy architecture: smolvla | pi0 (docs/pi0.md, \"Training\")")
      ->check(CLI::IsMember({"smolvla", "pi0"}))->capture_default_str();
  cmd->add_option("--demos", o->job.demos_path, "HDF5 demonstrations (data/demo_<i>/...)")->required();
  smolvla_only("--extra-demos",
               cmd->add_option("--extra-demos", o->job.extra_demos_paths,
                               "More demonstration files for the action training only (repeatable; e.g. takeover demos "
                               "from collect-demos --takeover-policy): the normaliser and the VLM stage use --demos alone"));
  cmd->add_option("--out", o->job.out_dir, "Output folder (checkpoints/, loss.jsonl, loss.png)")->required();
  cmd->add_option("--config", o->job.config_name, "Policy size: small | tiny")->check(CLI::IsMember({"small", "tiny"}));
  smolvla_only("--vision-width",
               cmd->add_option("--vision-width", o->job.vision.width, "Vision tower width (0: the config's; MLP 2x, a head per 32)")
                   ->check(guard_cli::NonNegative));
  smolvla_only("--vision-layers",
               cmd->add_option("--vision-layers", o->job.vision.n_layers, "Vision tower layers (0: the config's)")
                   ->check(guard_cli::NonNegative));
  smolvla_only("--pixel-shuffle", cmd->add_option("--pixel-shuffle", o->job.vision.scale_factor,
                  "Pixel-shuffle factor (0: the config's; 1: one image token per patch)")
      ->check(guard_cli::NonNegative));
  smolvla_only("--text-width", cmd->add_option("--text-width", o->job.text.width,
                  "VLM text width, a multiple of 64 (0: the config's); the expert follows at 0.75x with the same heads")
      ->check(guard_cli::NonNegative));
  smolvla_only("--text-layers",
               cmd->add_option("--text-layers", o->job.text.n_layers, "VLM text layers = expert layers (0: the config's)")
                   ->check(guard_cli::NonNegative));
  cmd->add_option("--state-dims", o->job.state_dims,
                  "First components of obs/robot_state the policy sees (0: all; 4 = tcp position + gripper opening, "
                  "without the velocities)")
      ->check(guard_cli::NonNegative);
  cmd->add_option("--steps", o->job.train.steps, "Optimisation steps")->check(guard_cli::Positive);
  cmd->add_option("--batch", o->job.train.batch_size, "Batch size")->check(guard_cli::Positive);
  cmd->add_option("--lr", o->job.train.lr, "Peak learning rate");
  cmd->add_option("--warmup", o->job.train.warmup_steps, "Linear warm-up steps");
  cmd->add_option("--decay-lr", o->job.train.decay_lr, "Final learning rate of the cosine decay");
  cmd->add_option("--clip", o->job.train.grad_clip_norm, "Gradient clipping norm (<= 0: off)");
  cmd->add_option("--shift", o->job.train.shift_pixels, "Random-shift augmentation in pixels (0: off)");
  cmd->add_option("--camera-shift", o->job.train.camera_shift_pixels,
                  "Per-camera shifts instead of --shift, one per camera in the policy's camera order, e.g. 4,0 (agentview "
                  "shifted, the wrist camera not)")
      ->delimiter(',')
      ->check(CLI::NonNegativeNumber);
  cmd->add_option("--state-noise", o->job.train.state_noise,
                  "Std of Gaussian noise on the normalised training state (0: off; inference sees the clean state)");
  cmd->add_option("--tasks-per-batch", o->job.train.tasks_per_batch,
                  "Tasks mixed in each batch (one forward per task; 1: every batch from one task)")
      ->check(guard_cli::Positive);
  cmd->add_option("--sampling", o->job.train.sampling,
                  "demos: every task equally often (a demo, then a frame of it, uniformly); frames: every frame "
                  "of the dataset equally likely (LeRobot's shuffling), so long tasks are trained on more")
      ->check(CLI::IsMember({"demos", "frames"}));
  cmd->add_option("--padding-loss", o->job.train.padding_loss,
                  "Loss over the zero-padded action dims: balanced (real-dims mean + padding mean), all (LeRobot's "
                  "mean over every dim) or none (real dims only)")
      ->check(CLI::IsMember({"balanced", "all", "none"}))->capture_default_str();
  cmd->add_option("--freeze", o->job.train.freeze,
                  "Parameters held fixed in action training: none; vision (the vision tower, LeRobot's "
                  "freeze_vision_encoder); vlm (vision tower, connector and text layers: only state_proj and the "
                  "expert train, LeRobot's train_expert_only)")
      ->check(CLI::IsMember({"none", "vision", "vlm"}))->capture_default_str();
  smolvla_only("--init", cmd->add_option("--init", o->job.init_from,
                  "Start from a pretrained_model folder's weights and tokenizer (e.g. OUT/vlm_stage/pretrained_model "
                  "of an earlier run) with a fresh optimizer and schedule"));
  smolvla_only("--ema-decay", cmd->add_option("--ema-decay", o->job.train.ema_decay,
                  "Keep a moving average of the weights with this decay, e.g. 0.999, and write it as the checkpoint's "
                  "pretrained_model (the optimised weights go to training_state/raw_model; 0: none)")
                  ->check(CLI::Range(0.0, 0.999999)));
  cmd->add_option("--flow-samples", o->job.train.flow_samples,
                  "Flow-matching (time, noise) draws per sample, sharing the sample's prefix cache (1: one)")
      ->check(guard_cli::Positive);
  smolvla_only("--tokenizer", cmd->add_option("--tokenizer", o->job.tokenizer,
                  "word (WordLevel over the instructions' words) or bpe (byte-level BPE trained on the distinct "
                  "instructions: paraphrases share pieces, an unseen word is spelled in pieces)")
      ->check(CLI::IsMember({"word", "bpe"}))->capture_default_str());
  smolvla_only("--bpe-vocab",
               cmd->add_option("--bpe-vocab", o->job.bpe_vocab, "BPE vocabulary size (specials + 256 bytes + merges)")
                   ->check(CLI::Range(258, 1 << 20))->capture_default_str());
  smolvla_only("--vlm-steps", cmd->add_option("--vlm-steps", o->job.vlm.steps,
                  "Steps of the VLM stage before action training (0: none): the prefix learns to name, find and "
                  "place the instruction's object from obs/grounding (tabletop-goal demos)")
      ->check(guard_cli::NonNegative));
  smolvla_only("--vlm-lr", cmd->add_option("--vlm-lr", o->job.vlm.lr, "Peak learning rate of the VLM stage")->capture_default_str());
  smolvla_only("--vlm-batch", cmd->add_option("--vlm-batch", o->job.vlm.batch_size, "Batch size of the VLM stage")
                                  ->check(guard_cli::Positive)->capture_default_str());
  smolvla_only("--vlm-head-input",
               cmd->add_option("--vlm-head-input", o->job.vlm.head_input,
                               "What the VLM stage's head reads over the language positions: cache_values (the last "
                               "layer's cached values, what the expert attends to) or hidden (the last layer's output, "
                               "which no expert layer sees; the runs before this option)")
                   ->check(CLI::IsMember({"cache_values", "hidden"}))->capture_default_str());
  smolvla_only("--vlm-colour-swap",
               cmd->add_option("--vlm-colour-swap", o->job.vlm.colour_swap,
                               "Probability that a VLM-stage batch group's instruction has its colour words renamed "
                               "(and its labels with them), so that the stage must find the named cube in the image "
                               "rather than read it off the gripper (needs demos with the cube columns)")
                   ->check(CLI::Range(0.0, 1.0))->capture_default_str());
  smolvla_only("--vlm-xy-weight", cmd->add_option("--vlm-xy-weight", o->job.vlm.xy_weight,
                                                  "Weight of the position term in the VLM stage's loss")
                                      ->check(guard_cli::Positive)->capture_default_str());
  smolvla_only("--vlm-offset-weight",
               cmd->add_option("--vlm-offset-weight", o->job.vlm.offset_weight,
                               "Weight of the VLM stage's offset term: where the target and the place are from the "
                               "gripper (0: no offset outputs)")
                   ->check(guard_cli::NonNegative)->capture_default_str());
  pi0_only("--spm-vocab",
           cmd->add_option("--spm-vocab", o->spm_vocab,
                           "Pi0: vocabulary bound of the sentencepiece tokenizer trained on the distinct instructions")
               ->check(CLI::Range(8, 1 << 20))->capture_default_str());
  cmd->add_option("--seed", o->job.train.seed, "Seed of the weights, batches, noise and augmentation (and of the VLM stage)");
  cmd->add_option("--log-every", o->job.train.log_every, "Steps between loss.jsonl lines")->check(guard_cli::Positive);
  cmd->add_option("--save-every", o->job.train.save_every, "Steps between checkpoints (0: only at the end)");
  cmd->add_option("--threads", o->threads,
                  "SmolVLA: worker threads over a batch's instruction groups, one libtorch thread each (the result does "
                  "not depend on it; use the machine's cores for one job alone). Pi0: libtorch intra-op threads (0: library default)")
      ->check(guard_cli::NonNegative);
  cmd->add_flag("--resume", o->job.resume, "Continue from OUT/checkpoints/last");
  cmd->add_flag("--quiet", o->quiet, "No progress bar");
  cmd->callback([o] { run(*o); });
}

}  // namespace

GUARD_REGISTER_COMMAND(setup);
