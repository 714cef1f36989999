// SmolVLA (guard/policies/smolvla) as the closed loop's LoopPolicy: simulator
// frames -> SmolVLA image preprocessing, the instruction -> tokenizer (task +
// "\n", right padding), robot state -> normalised padded state; chunks ->
// unnormalised actions, the first four dimensions [dx, dy, dz, grip] clipped
// to [-1, 1]. Camera keys map in order: agentview, then eye-in-hand.
#pragma once

#include <memory>
#include <mutex>
#include <string>

#include "guard/policies/smolvla/policy.h"
#include "guard/policies/smolvla/tokenizer.h"
#include "guard/rollout/loop_policy.h"

namespace guard::rollout {

class SmolVlaLoopPolicy : public LoopPolicy {
 public:
  // Takes a model and its tokenizer; n_action_steps <= 0 uses the model's config; `gripper`:
  // how to_env_actions makes the grip command (loop_policy.h).
  SmolVlaLoopPolicy(std::unique_ptr<smolvla::SmolVLA> model, smolvla::Tokenizer tokenizer, int n_action_steps = 0,
                    GripperMode gripper = GripperMode::kContinuous);
  // Loads a LeRobot-layout checkpoint folder and its tokenizer.json; throws
  // naming the file when the tokenizer is missing.
  static std::unique_ptr<SmolVlaLoopPolicy> load(const std::string& dir, int n_action_steps = 0,
                                                 GripperMode gripper = GripperMode::kContinuous);

  EncodedObservation encode(const sim::Observation& obs) override;
  KVCache cache_from_embeddings(const at::Tensor& embeddings, const std::vector<TokenKind>& kinds) override;
  bool supports_embedding_target() const override { return true; }
  FlowActionHead& head() override { return model_->expert(); }
  HeadFeatures head_features(const at::Tensor& x_t, const at::Tensor& t, const EncodedObservation& enc) override;
  std::vector<sim::Action> to_env_actions(const at::Tensor& chunk, int n) override;
  int n_action_steps() const override { return n_action_steps_; }
  GripperMode gripper_mode() const override { return gripper_; }
  int n_flow_steps() const override { return static_cast<int>(model_->config().num_steps); }
  // "smolvla-<16 hex>": FNV-1a over every parameter (name, shape, float32 bytes),
  // the normaliser's statistics, n_action_steps, a binary gripper mode and the token ids
  // of the ten tabletop instructions; computed once (thread-safe).
  std::string identity() override;

  // The model and its tokenizer.
  smolvla::SmolVLA& model() { return *model_; }
  const smolvla::Tokenizer& tokenizer() const { return tokenizer_; }

 private:
  std::unique_ptr<smolvla::SmolVLA> model_;
  smolvla::Tokenizer tokenizer_;
  int n_action_steps_;
  GripperMode gripper_;
  std::once_flag identity_once_;
  std::string identity_;
};

// A tiny random-weight SmolVLA for the tabletop suite (smoke runs and tests):
// SmolVLAConfig::tiny() with the robot state, 16 language slots and a WordLevel
// tokenizer over the ten instructions.
struct TinyTabletopSpec {
  smolvla::SmolVLAConfig config;
  smolvla::Tokenizer tokenizer;
};
TinyTabletopSpec tiny_tabletop_spec();

}  // namespace guard::rollout
