#include "guard/rollout/pi0_loop_policy.h"

#include <torch/torch.h>

#include <algorithm>
#include <atomic>
#include <stdexcept>
#include <unordered_map>

#include "guard/policies/pi0/checkpoint.h"
#include "guard/policies/pi0/preprocess.h"
#include "guard/policies/smolvla/preprocess.h"
#include "guard/sim/tasks.h"
#include "rollout/policy_digest.h"
#include "rollout/env_actions.h"

namespace guard::rollout {

namespace {

std::atomic<std::uint64_t> next_serial{1};

// The calling thread's head per Pi0LoopPolicy (by serial): the one its last encode() bound.
std::unordered_map<std::uint64_t, std::shared_ptr<pi0::Pi0Head>>& thread_bindings() {
  thread_local std::unordered_map<std::uint64_t, std::shared_ptr<pi0::Pi0Head>> bindings;
  return bindings;
}

}  // namespace

Pi0LoopPolicy::Pi0LoopPolicy(std::unique_ptr<pi0::Pi0> model, pi0::Pi0Tokenizer tokenizer, int n_action_steps,
                             GripperMode gripper)
    : model_(std::move(model)), tokenizer_(std::move(tokenizer)), gripper_(gripper), serial_(next_serial.fetch_add(1)) {
  if (!model_) throw std::invalid_argument("pi0 loop policy: no model");
  const auto& c = model_->config();
  n_action_steps_ = n_action_steps > 0 ? n_action_steps : static_cast<int>(c.n_action_steps);
  if (n_action_steps_ > c.chunk_size)
    throw std::invalid_argument("pi0 loop policy: n_action_steps " + std::to_string(n_action_steps_) +
                                " exceeds the chunk size " + std::to_string(c.chunk_size));
  if (c.action_dim < 4)
    throw std::invalid_argument("pi0 loop policy: the model's action_dim is " + std::to_string(c.action_dim) +
                                ", the simulator needs 4 ([dx, dy, dz, grip])");
  if (tokenizer_.vocab_size() > c.vocab_size)
    throw std::invalid_argument("pi0 loop policy: the tokenizer has " + std::to_string(tokenizer_.vocab_size()) +
                                " pieces, the model's embedding table " + std::to_string(c.vocab_size) + " rows");
  model_->set_trainable(false);
}

Pi0LoopPolicy::~Pi0LoopPolicy() { thread_bindings().erase(serial_); }

std::unique_ptr<Pi0LoopPolicy> Pi0LoopPolicy::load(const std::string& dir, int n_action_steps, GripperMode gripper) {
  // DIR/tokenizer.model or DIR/tokenizer/tokenizer.model; one line naming the folder otherwise
  const std::string tok = pi0::find_pi0_tokenizer(dir);
  return std::make_unique<Pi0LoopPolicy>(pi0::load_pi0(dir), pi0::Pi0Tokenizer(tok), n_action_steps, gripper);
}

std::string Pi0LoopPolicy::identity() {
  std::call_once(identity_once_, [this] {
    digest::Fnv64 f;
    digest::parameters(f, model_->named_parameters());
    digest::normalizer(f, model_->normalizer());
    f.value<std::int64_t>(n_action_steps_);
    if (gripper_ == GripperMode::kBinary) f.value<std::int64_t>(1);  // continuous: the digest of every run before the option
    const auto L = model_->config().tokenizer_max_length;
    for (const auto& t : sim::tabletop_tasks()) {
      const auto tokens = tokenizer_.encode(t.instruction, L);
      for (std::size_t i = 0; i < tokens.ids.size(); ++i) {
        f.value<std::int64_t>(tokens.ids[i]);
        f.value<std::uint8_t>(tokens.mask[i] ? 1 : 0);
      }
    }
    identity_ = f.tag("pi0");
  });
  return identity_;
}

pi0::Pi0Inputs Pi0LoopPolicy::inputs(const sim::Observation& obs) const {
  torch::NoGradGuard ng;
  const auto& c = model_->config();
  const auto side = c.vision.image_size;
  pi0::Pi0Inputs in;
  // camera 0 = agentview, camera 1 = eye-in-hand, further cameras absent (-1 images, padding positions)
  const std::vector<const std::vector<std::uint8_t>*> frames = {&obs.agentview_rgb, &obs.eye_in_hand_rgb};
  std::vector<at::Tensor> cams;
  for (std::int64_t k = 0; k < c.n_cameras; ++k) {
    if (k < static_cast<std::int64_t>(frames.size())) {
      const auto* img = frames[static_cast<std::size_t>(k)];
      if (img->empty()) throw std::invalid_argument("pi0 loop policy: the observation has no image (render off?)");
      if (img->size() != static_cast<std::size_t>(obs.height) * obs.width * 3)
        throw std::invalid_argument("pi0 loop policy: a frame has " + std::to_string(img->size()) + " bytes, expected " +
                                    std::to_string(obs.height) + " x " + std::to_string(obs.width) + " x 3");
      auto u8 = torch::from_blob(const_cast<std::uint8_t*>(img->data()), {1, obs.height, obs.width, 3}, torch::kUInt8);
      cams.push_back(pi0::preprocess_frames_u8(u8, side));  // (1, 3, S, S)
      in.camera_present.push_back(true);
    } else {
      cams.push_back(torch::full({1, 3, side, side}, pi0::kImagePadValue));
      in.camera_present.push_back(false);
    }
  }
  in.images = torch::stack(cams, 1);  // (1, C, 3, S, S)
  const auto L = c.tokenizer_max_length;
  const pi0::Pi0Tokens tokens = tokenizer_.encode(obs.instruction, L);
  auto lang = smolvla::language_tensors(tokens.ids, tokens.mask, 1);
  in.tokens = std::move(lang.tokens);
  in.token_mask = std::move(lang.mask);
  return in;
}

at::Tensor Pi0LoopPolicy::state(const sim::Observation& obs) const {
  torch::NoGradGuard ng;
  const auto& c = model_->config();
  auto raw = torch::zeros({1, c.state_dim});
  for (std::int64_t i = 0; i < std::min<std::int64_t>(c.state_dim, sim::kRobotStateDim); ++i)
    raw[0][i] = obs.robot_state[static_cast<std::size_t>(i)];
  return model_->normalize_state(raw);  // (1, max_state_dim)
}

EncodedObservation Pi0LoopPolicy::encode(const sim::Observation& obs) {
  torch::NoGradGuard ng;
  const pi0::Pi0Inputs in = inputs(obs);
  auto emb = model_->prefix().embed(in);
  auto out = model_->prefix().run(emb);
  auto head = std::make_shared<pi0::Pi0Head>(model_->expert(), state(obs));
  thread_bindings()[serial_] = head;
  EncodedObservation enc;
  enc.cache = std::move(out.cache);
  enc.pooled = out.pooled;
  enc.embeddings = emb.embeddings;
  enc.head = std::move(head);
  return enc;
}

KVCache Pi0LoopPolicy::cache_from_embeddings(const at::Tensor& embeddings, const std::vector<TokenKind>& kinds) {
  pi0::Pi0PrefixEmbedding e;
  e.embeddings = embeddings;
  e.kinds = kinds;
  return model_->prefix().run(e).cache;
}

FlowActionHead& Pi0LoopPolicy::head() {
  auto& bindings = thread_bindings();
  const auto it = bindings.find(serial_);
  if (it == bindings.end())
    throw std::logic_error(
        "pi0 loop policy: head() before encode() on this thread (Pi0's head is bound to an observation's state: "
        "use head_for(encoded observation))");
  return *it->second;
}

pi0::Pi0Head& Pi0LoopPolicy::head_of(const EncodedObservation& enc) {
  auto* h = dynamic_cast<pi0::Pi0Head*>(enc.head.get());
  if (!h)
    throw std::invalid_argument("pi0 loop policy: the encoded observation carries no Pi0 head (encode it with a Pi0LoopPolicy)");
  return *h;
}

HeadFeatures Pi0LoopPolicy::head_features(const at::Tensor& x_t, const at::Tensor& t, const EncodedObservation& enc) {
  torch::NoGradGuard ng;
  auto out = head_of(enc).forward(x_t, t, enc.cache, nullptr);
  return {out.velocity, out.pre_velocity};
}

std::vector<sim::Action> Pi0LoopPolicy::to_env_actions(const at::Tensor& chunk, int n) {
  torch::NoGradGuard ng;
  return detail::env_actions(model_->unnormalize_actions(chunk), n, gripper_);
}

}  // namespace guard::rollout
