// A tiny deterministic LoopPolicy for the rollout tests: a linear "VLM"
// (image patches, hashed words and the state become token embeddings; each
// cache layer's keys/values are fixed random linear maps of them) and a tiny
// SmolVLA action expert with random weights.
#pragma once

#include <ATen/CPUGeneratorImpl.h>
#include <torch/torch.h>

#include <memory>
#include <sstream>

#include "guard/policies/smolvla/expert.h"
#include "guard/rollout/loop_policy.h"

namespace guard::testing {

class TinyLoopPolicy : public rollout::LoopPolicy {
 public:
  static constexpr int kE = 24, kLang = 8, kPatch = 16;

  explicit TinyLoopPolicy(std::uint64_t seed) : seed_(seed) {
    smolvla::ExpertConfig c;
    c.n_layers = 2;
    c.width = 32;
    c.n_heads = 2;
    c.n_kv_heads = 1;
    c.head_dim = 8;
    c.mlp_dim = 48;
    c.chunk_size = 10;
    c.max_action_dim = 8;
    expert_ = std::make_unique<smolvla::ActionExpert>(c, seed);
    auto gen = at::detail::createCPUGenerator(seed + 1);
    patch_proj_ = torch::randn({kPatch * kPatch * 3, kE}, gen) * 0.05;
    words_ = torch::randn({64, kE}, gen);
    state_proj_ = torch::randn({8, kE}, gen);
    for (int l = 0; l < 2; ++l) {
      wk_.push_back(torch::randn({kE, 8}, gen) / std::sqrt(double(kE)));
      wv_.push_back(torch::randn({kE, 8}, gen) / std::sqrt(double(kE)));
    }
  }

  rollout::EncodedObservation encode(const sim::Observation& obs) override {
    std::vector<at::Tensor> tokens;
    std::vector<TokenKind> kinds;
    for (const auto* img : {&obs.agentview_rgb, &obs.eye_in_hand_rgb}) {
      auto t = torch::from_blob(const_cast<std::uint8_t*>(img->data()), {obs.height, obs.width, 3}, torch::kUInt8)
                   .to(torch::kFloat) / 255.0;
      const int g = obs.height / kPatch;
      auto patches = t.view({g, kPatch, g, kPatch, 3}).permute({0, 2, 1, 3, 4}).reshape({g * g, -1});
      tokens.push_back(torch::matmul(patches * 2 - 1, patch_proj_));
      for (int i = 0; i < g * g; ++i) kinds.push_back(TokenKind::kVisual);
    }
    std::istringstream words(obs.instruction);
    std::string w;
    std::vector<std::int64_t> ids;
    while (words >> w && ids.size() < kLang) ids.push_back(static_cast<std::int64_t>(std::hash<std::string>{}(w) % 64));
    auto lang = torch::zeros({kLang, kE});
    for (std::size_t i = 0; i < ids.size(); ++i) lang[i] = words_[ids[i]];
    tokens.push_back(lang);
    for (int i = 0; i < kLang; ++i) kinds.push_back(i < static_cast<int>(ids.size()) ? TokenKind::kLanguage : TokenKind::kPadding);
    auto state = torch::from_blob(const_cast<float*>(obs.robot_state.data()), {1, 8}, torch::kFloat).clone();
    tokens.push_back(torch::matmul(state, state_proj_));
    kinds.push_back(TokenKind::kOther);
    rollout::EncodedObservation enc;
    enc.embeddings = torch::cat(tokens, 0).unsqueeze(0);  // (1, N, E)
    enc.cache = cache_from_embeddings(enc.embeddings, kinds);
    auto valid = enc.cache.attend_mask().to(torch::kFloat).view({1, -1, 1});
    enc.pooled = (enc.embeddings * valid).sum(1) / valid.sum();
    return enc;
  }

  KVCache cache_from_embeddings(const at::Tensor& e, const std::vector<TokenKind>& kinds) override {
    KVCache c;
    c.kinds = kinds;
    for (int l = 0; l < 2; ++l) {
      c.keys.push_back(torch::matmul(e, wk_[l]).unsqueeze(1));    // (B, 1, N, 8)
      c.values.push_back(torch::matmul(e, wv_[l]).unsqueeze(1));
    }
    return c;
  }
  bool supports_embedding_target() const override { return true; }
  FlowActionHead& head() override { return *expert_; }
  rollout::HeadFeatures head_features(const at::Tensor& x, const at::Tensor& t, const rollout::EncodedObservation& enc) override {
    auto out = expert_->forward(x, t, enc.cache, nullptr);
    return {out.velocity, out.pre_velocity};
  }
  std::vector<sim::Action> to_env_actions(const at::Tensor& chunk, int n) override {
    auto a = chunk[0].narrow(1, 0, 4).clamp(-1, 1).contiguous();
    std::vector<sim::Action> out;
    for (int i = 0; i < n && i < a.size(0); ++i)
      out.push_back({a[i][0].item<float>(), a[i][1].item<float>(), a[i][2].item<float>(), a[i][3].item<float>()});
    return out;
  }
  int n_action_steps() const override { return 10; }
  int n_flow_steps() const override { return 4; }
  // Its weights follow from the seed.
  std::string identity() override { return "tiny-loop-" + std::to_string(seed_); }

 private:
  std::unique_ptr<smolvla::ActionExpert> expert_;
  std::uint64_t seed_ = 0;
  at::Tensor patch_proj_, words_, state_proj_;
  std::vector<at::Tensor> wk_, wv_;
};

}  // namespace guard::testing
