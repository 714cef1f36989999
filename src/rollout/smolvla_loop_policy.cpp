#include "guard/rollout/smolvla_loop_policy.h"

#include <torch/torch.h>

#include <algorithm>
#include <cstdio>
#include <filesystem>
#include <stdexcept>

#include "guard/policies/smolvla/checkpoint.h"
#include "guard/policies/smolvla/preprocess.h"
#include "guard/sim/tasks.h"
#include "rollout/policy_digest.h"
#include "rollout/env_actions.h"

namespace guard::rollout {

SmolVlaLoopPolicy::SmolVlaLoopPolicy(std::unique_ptr<smolvla::SmolVLA> model, smolvla::Tokenizer tokenizer,
                                     int n_action_steps, GripperMode gripper)
    : model_(std::move(model)), tokenizer_(std::move(tokenizer)), gripper_(gripper) {
  const auto& c = model_->config();
  n_action_steps_ = n_action_steps > 0 ? n_action_steps : static_cast<int>(c.n_action_steps);
  if (n_action_steps_ > c.expert.chunk_size)
    throw std::invalid_argument("smolvla loop policy: n_action_steps " + std::to_string(n_action_steps_) +
                                " exceeds the chunk size " + std::to_string(c.expert.chunk_size));
  if (c.prefix.n_cameras != 2)
    throw std::invalid_argument("smolvla loop policy: the tabletop suite has 2 cameras, the model expects " +
                                std::to_string(c.prefix.n_cameras));
  if (c.action_dim < 4)
    throw std::invalid_argument("smolvla loop policy: the model's action_dim is " + std::to_string(c.action_dim) +
                                ", the simulator needs 4 ([dx, dy, dz, grip])");
  model_->set_trainable(false);
}

TinyTabletopSpec tiny_tabletop_spec() {
  std::vector<std::string> texts;
  for (const auto& t : sim::tabletop_tasks()) texts.push_back(t.instruction);
  TinyTabletopSpec s{smolvla::SmolVLAConfig::tiny(), smolvla::Tokenizer::build_word_level(texts)};
  s.config.state_dim = sim::kRobotStateDim;
  s.config.tokenizer_max_length = 16;
  s.config.prefix.text.vocab_size = std::max<std::int64_t>(s.config.prefix.text.vocab_size, s.tokenizer.vocab_size());
  return s;
}

std::unique_ptr<SmolVlaLoopPolicy> SmolVlaLoopPolicy::load(const std::string& dir, int n_action_steps, GripperMode gripper) {
  // DIR/tokenizer/tokenizer.json (newer LeRobot) or DIR/tokenizer.json; one line naming what is missing otherwise.
  const std::string tok = smolvla::find_tokenizer_file(dir);
  return std::make_unique<SmolVlaLoopPolicy>(smolvla::load_smolvla(dir), smolvla::Tokenizer::from_file(tok),
                                             n_action_steps, gripper);
}

std::string SmolVlaLoopPolicy::identity() {
  std::call_once(identity_once_, [this] {
    digest::Fnv64 f;
    digest::parameters(f, model_->named_parameters());
    digest::normalizer(f, model_->normalizer());
    f.value<std::int64_t>(n_action_steps_);
    if (gripper_ == GripperMode::kBinary) f.value<std::int64_t>(1);  // continuous: the digest of every run before the option
    for (const auto& t : sim::tabletop_tasks())
      for (auto id : tokenizer_.encode(t.instruction)) f.value<std::int64_t>(id);
    identity_ = f.tag("smolvla");
  });
  return identity_;
}

EncodedObservation SmolVlaLoopPolicy::encode(const sim::Observation& obs) {
  torch::NoGradGuard ng;
  const auto& c = model_->config();
  const auto side = c.prefix.vision.image_size;
  smolvla::PrefixInputs in;
  std::vector<at::Tensor> cams;
  for (const auto* img : {&obs.agentview_rgb, &obs.eye_in_hand_rgb}) {
    if (img->empty()) throw std::invalid_argument("smolvla loop policy: the observation has no image (render off?)");
    auto u8 = torch::from_blob(const_cast<std::uint8_t*>(img->data()), {1, obs.height, obs.width, 3}, torch::kUInt8);
    cams.push_back(smolvla::preprocess_frames_u8(u8, side));  // (1, 3, S, S)
  }
  in.images = torch::stack(cams, 1);  // (1, C, 3, S, S)
  auto lang = smolvla::language_tensors(tokenizer_.encode_task(obs.instruction, c.tokenizer_max_length), 1);
  in.tokens = std::move(lang.tokens);
  in.token_mask = std::move(lang.mask);
  auto state = torch::zeros({1, c.state_dim});
  for (std::int64_t i = 0; i < std::min<std::int64_t>(c.state_dim, sim::kRobotStateDim); ++i)
    state[0][i] = obs.robot_state[static_cast<std::size_t>(i)];
  in.state = model_->normalize_state(state);
  auto emb = model_->prefix().embed(in);
  auto out = model_->prefix().run(emb);
  EncodedObservation enc;
  enc.cache = std::move(out.cache);
  enc.pooled = out.pooled;
  enc.embeddings = emb.embeddings;
  return enc;
}

KVCache SmolVlaLoopPolicy::cache_from_embeddings(const at::Tensor& embeddings, const std::vector<TokenKind>& kinds) {
  smolvla::PrefixEmbedding e;
  e.embeddings = embeddings;
  e.kinds = kinds;
  return model_->prefix().run(e).cache;
}

HeadFeatures SmolVlaLoopPolicy::head_features(const at::Tensor& x_t, const at::Tensor& t, const EncodedObservation& enc) {
  torch::NoGradGuard ng;
  auto out = model_->expert().forward(x_t, t, enc.cache, nullptr);
  return {out.velocity, out.pre_velocity};
}

std::vector<sim::Action> SmolVlaLoopPolicy::to_env_actions(const at::Tensor& chunk, int n) {
  torch::NoGradGuard ng;
  return detail::env_actions(model_->unnormalize_actions(chunk), n, gripper_);
}

}  // namespace guard::rollout
