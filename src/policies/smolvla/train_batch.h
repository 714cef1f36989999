// What the two training stages share (private to guard_policies): the seeded
// draw of a step's (demo, frame) pairs grouped by instruction, and the prefix
// inputs of one group (frames preprocessed with the random-shift augmentation,
// normalised state with optional noise, the group's language tokens). The
// action stage (train.cpp) adds the action chunks, the VLM stage
// (vlm_stage.cpp) the grounding rows.
#pragma once

#include <ATen/core/Generator.h>

#include <cstdint>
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

// The tokens of every instruction of the demos, for the policy's language input.
std::map<std::string, TokenizedText> encode_instructions(const Tokenizer& tokenizer, const std::vector<Demo>& demos,
                                                         std::int64_t max_length);

// The prefix inputs of one group: per sample its cameras' frames (random shift of up to
// shift_pixels, replicate padding, two offsets drawn from gen per camera), its normalised
// state (+ N(0, state_noise^2) on the policy's own components, drawn after the frames), and
// the group's tokens.
PrefixInputs frame_inputs(SmolVLA& policy, const std::vector<Demo>& demos, const BatchDraw& draw,
                          const TokenizedText& tokens, std::int64_t shift_pixels, double state_noise, at::Generator& gen);

}  // namespace smolvla
}  // namespace guard
