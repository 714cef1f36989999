// Pi0 (guard/policies/pi0) as the closed loop's LoopPolicy, for a LeRobot
// "pi0" folder:
//   frames       -> pi0/preprocess.h ([-1, 1], aspect-preserving resize with
//                   centred -1 padding to the vision tower's side); camera keys
//                   map in order: camera 0 = agentview, camera 1 = eye-in-hand,
//                   any further camera absent (padding positions, as LeRobot's
//                   missing cameras); a one-camera model sees agentview only
//   instruction  -> Pi0Tokenizer: [<bos>] + task + "\n", right-padded with a
//                   false mask to tokenizer_max_length
//   robot state  -> the first min(state_dim, 8) values (the rest 0, as
//                   SmolVlaLoopPolicy does), normalised, zero-padded to max_state_dim
//   chunk        -> unnormalised, the first four dims [dx, dy, dz, grip] clipped to [-1, 1]
//
// encode() runs the PaliGemma prefix: the KV cache (visual / language /
// padding labels; no state position), the pooled prefix state and the token
// embeddings (the embedding target: Pi0Prefix::run recomputes the cache from
// embeddings, differentiably, so supports_embedding_target() is true).
//
// The head and threads: the state is the first token of the expert's suffix,
// not in the cache, so every encode(obs) makes a fresh Pi0Head bound to obs's
// state and returns it in EncodedObservation::head; head_for(enc) and
// head_features(x, t, enc) use it. The loop, the runner, the embedding target
// and the monitors ask head_for(enc), so `--jobs N` threads sharing one policy
// each use their own observation's state, and an asynchronous probe keeps its
// head alive through the shared pointer. head() without an observation returns
// the head bound by the calling thread's last encode() through this policy (a
// per-thread binding: another thread's encode() never changes it); before any
// encode() on the thread it throws std::logic_error. Each binding is one small
// state tensor held until its thread ends. The model itself is frozen and
// holds no per-call state (concurrent forward calls are safe).
#pragma once

#include <cstdint>
#include <memory>
#include <mutex>
#include <string>

#include "guard/policies/pi0/policy.h"
#include "guard/policies/pi0/tokenizer.h"
#include "guard/rollout/loop_policy.h"

namespace guard::rollout {

class Pi0LoopPolicy : public LoopPolicy {
 public:
  // Takes a model and its tokenizer; n_action_steps <= 0 uses the model's config.
  // Throws std::invalid_argument when n_action_steps exceeds the chunk, the model
  // executes fewer than 4 action dims or the tokenizer's ids exceed the vocabulary.
  // `gripper`: how to_env_actions makes the grip command (loop_policy.h).
  Pi0LoopPolicy(std::unique_ptr<pi0::Pi0> model, pi0::Pi0Tokenizer tokenizer, int n_action_steps = 0,
                GripperMode gripper = GripperMode::kContinuous);
  ~Pi0LoopPolicy() override;
  // Loads a LeRobot pi0 folder (pi0/checkpoint.h) and its tokenizer.model; throws
  // naming the folder when the tokenizer is missing.
  static std::unique_ptr<Pi0LoopPolicy> load(const std::string& dir, int n_action_steps = 0,
                                             GripperMode gripper = GripperMode::kContinuous);

  EncodedObservation encode(const sim::Observation& obs) override;
  KVCache cache_from_embeddings(const at::Tensor& embeddings, const std::vector<TokenKind>& kinds) override;
  bool supports_embedding_target() const override { return true; }
  // The head bound by this thread's last encode() (see above).
  FlowActionHead& head() override;
  std::int64_t chunk_size() override { return model_->config().chunk_size; }
  std::int64_t action_dim() override { return model_->config().max_action_dim; }
  // The velocity and pre-velocity of enc's head (its state) under enc's cache.
  HeadFeatures head_features(const at::Tensor& x_t, const at::Tensor& t, const EncodedObservation& enc) override;
  std::vector<sim::Action> to_env_actions(const at::Tensor& chunk, int n) override;
  int n_action_steps() const override { return n_action_steps_; }
  GripperMode gripper_mode() const override { return gripper_; }
  int n_flow_steps() const override { return static_cast<int>(model_->config().num_steps); }
  // "pi0-<16 hex>": FNV-1a over every parameter (name, shape, float32 bytes), the
  // normaliser's statistics, n_action_steps, a binary gripper mode and the token ids and
  // masks of the ten tabletop instructions; computed once (thread-safe).
  std::string identity() override;

  // The model inputs of an observation (images preprocessed, tokens, camera presence).
  pi0::Pi0Inputs inputs(const sim::Observation& obs) const;
  // The normalised padded state (1, max_state_dim) of an observation.
  at::Tensor state(const sim::Observation& obs) const;
  // The Pi0 head an encoded observation carries; throws std::invalid_argument when
  // it carries none (not encoded by a Pi0LoopPolicy).
  static pi0::Pi0Head& head_of(const EncodedObservation& enc);

  // The model and its tokenizer.
  pi0::Pi0& model() { return *model_; }
  const pi0::Pi0Tokenizer& tokenizer() const { return tokenizer_; }

 private:
  std::unique_ptr<pi0::Pi0> model_;
  pi0::Pi0Tokenizer tokenizer_;
  int n_action_steps_;
  GripperMode gripper_;
  std::uint64_t serial_;  // this policy's key in the per-thread bindings (never reused)
  std::once_flag identity_once_;
  std::string identity_;
};

}  // namespace guard::rollout
