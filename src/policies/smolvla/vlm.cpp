#include "guard/policies/smolvla/vlm.h"

#include <ATen/CPUGeneratorImpl.h>
#include <torch/torch.h>

#include <cmath>
#include <sstream>
#include <stdexcept>

#include "policies/smolvla/layers.h"

namespace guard {
namespace smolvla {

namespace {

std::string shape_str(const at::Tensor& t) {
  std::ostringstream os;
  os << t.sizes();
  return os.str();
}

}  // namespace

// VisionConfig, TextConfig, PrefixConfig: problems() and validate() are in config.cpp (torch-free).

namespace {

using detail::LlamaLayer;
using detail::RmsNorm;

// The SigLIP tower is the shared one (src/policies/common/layers.h, SiglipVision), under the
// same HF names (embeddings, encoder.layers.<i>, post_layernorm).
struct ModalityProjectionImpl : torch::nn::Module {
  ModalityProjectionImpl(std::int64_t in, std::int64_t out) {
    proj = register_module("proj", torch::nn::Linear(torch::nn::LinearOptions(in, out).bias(false)));
  }
  torch::nn::Linear proj{nullptr};
};
TORCH_MODULE(ModalityProjection);

struct ConnectorImpl : torch::nn::Module {
  ConnectorImpl(std::int64_t in, std::int64_t out) {
    modality_projection = register_module("modality_projection", ModalityProjection(in, out));
  }
  ModalityProjection modality_projection{nullptr};
};
TORCH_MODULE(Connector);

struct TextModelImpl : torch::nn::Module {
  explicit TextModelImpl(const TextConfig& c) {
    embed_tokens = register_module("embed_tokens", torch::nn::Embedding(c.vocab_size, c.width));
    layers = register_module("layers", torch::nn::ModuleList());
    for (std::int64_t i = 0; i < c.n_layers; ++i) {
      auto l = detail::llama_layer(c.width, c.n_heads, c.n_kv_heads, c.head_dim, c.width, c.mlp_dim, c.rms_norm_eps);
      layers->push_back(l);
      typed.push_back(l);
    }
    norm = register_module("norm", detail::llama_norm(c.width, c.rms_norm_eps));
  }
  torch::nn::Embedding embed_tokens{nullptr};
  torch::nn::ModuleList layers{nullptr};
  std::vector<LlamaLayer> typed;
  RmsNorm norm{nullptr};
};
TORCH_MODULE(TextModel);

// LeRobot's vlm_with_expert.vlm.model.
struct VlmModelImpl : torch::nn::Module {
  explicit VlmModelImpl(const PrefixConfig& c) {
    const auto& v = c.vision;
    vision_model = register_module("vision_model", common::SiglipVision(common::siglip_shape_of(v)));
    connector = register_module("connector", Connector(v.width * v.scale_factor * v.scale_factor, c.text.width));
    text_model = register_module("text_model", TextModel(c.text));
  }
  common::SiglipVision vision_model{nullptr};
  Connector connector{nullptr};
  TextModel text_model{nullptr};
};
TORCH_MODULE(VlmModel);

struct PrefixRootImpl : torch::nn::Module {
  explicit PrefixRootImpl(const PrefixConfig& c) {
    vlm = register_module("vlm", VlmModel(c));
    state_proj = register_module("state_proj", torch::nn::Linear(c.max_state_dim, c.text.width));
  }
  VlmModel vlm{nullptr};
  torch::nn::Linear state_proj{nullptr};
};
TORCH_MODULE(PrefixRoot);

// Idefics3 pixel shuffle: (B, P, D) -> (B, P / s^2, D s^2).
torch::Tensor idefics_pixel_shuffle(const torch::Tensor& x, std::int64_t s) {
  const auto B = x.size(0), P = x.size(1), D = x.size(2);
  const auto h = static_cast<std::int64_t>(std::llround(std::sqrt(static_cast<double>(P))));
  const auto w = h;
  auto y = x.view({B, h, w, D}).view({B, h, w / s, D * s}).permute({0, 2, 1, 3});
  y = y.reshape({B, w / s, h / s, D * s * s}).permute({0, 2, 1, 3});
  return y.reshape({B, P / (s * s), D * s * s});
}

}  // namespace

struct VlmPrefix::Impl {
  PrefixConfig config;
  PrefixRoot root{nullptr};
};

VlmPrefix::VlmPrefix(const PrefixConfig& config, std::uint64_t seed) : impl_(std::make_unique<Impl>()) {
  config.validate();
  impl_->config = config;
  impl_->root = PrefixRoot(config);
  auto gen = at::detail::createCPUGenerator(seed);
  detail::init_uniform(*impl_->root, gen);
  detail::set_requires_grad(*impl_->root, false);
}

VlmPrefix::~VlmPrefix() = default;

const PrefixConfig& VlmPrefix::config() const { return impl_->config; }
torch::nn::Module& VlmPrefix::module() { return *impl_->root; }
void VlmPrefix::set_trainable(bool trainable) { detail::set_requires_grad(*impl_->root, trainable); }

std::vector<std::pair<std::string, at::Tensor>> VlmPrefix::named_parameters() const {
  std::vector<std::pair<std::string, at::Tensor>> out;
  for (const auto& p : impl_->root->vlm->named_parameters(true))
    out.emplace_back("model.vlm_with_expert.vlm.model." + p.key(), p.value());
  for (const auto& p : impl_->root->state_proj->named_parameters(true))
    out.emplace_back("model.state_proj." + p.key(), p.value());
  return out;
}

std::int64_t VlmPrefix::parameter_count() const {
  std::int64_t n = 0;
  for (auto& p : named_parameters()) n += p.second.numel();
  return n;
}

at::Tensor VlmPrefix::embed_images(const at::Tensor& images) {
  const auto& c = impl_->config;
  const auto& vc = c.vision;
  if (images.dim() != 5 || images.size(1) != c.n_cameras || images.size(2) != 3 || images.size(3) != vc.image_size ||
      images.size(4) != vc.image_size)
    throw std::invalid_argument("smolvla prefix: images have shape " + shape_str(images) + ", expected [B, " +
                                std::to_string(c.n_cameras) + ", 3, " + std::to_string(vc.image_size) + ", " +
                                std::to_string(vc.image_size) + "]");
  const auto B = images.size(0), C = images.size(1);
  auto x = impl_->root->vlm->vision_model->forward(
      images.reshape({B * C, 3, vc.image_size, vc.image_size}));             // (BC, P, Dv) after post_layernorm
  x = idefics_pixel_shuffle(x, vc.scale_factor);                                    // (BC, T, Dv s^2)
  x = impl_->root->vlm->connector->modality_projection->proj(x);           // (BC, T, E)
  x = x * std::sqrt(static_cast<double>(c.text.width));
  return x.reshape({B, C * x.size(1), c.text.width});
}

PrefixEmbedding VlmPrefix::embed(const PrefixInputs& in) {
  const auto& c = impl_->config;
  auto img = embed_images(in.images);
  const auto B = img.size(0);
  if (in.tokens.dim() != 2 || in.tokens.size(0) != B)
    throw std::invalid_argument("smolvla prefix: tokens have shape " + shape_str(in.tokens) + ", expected [" +
                                std::to_string(B) + ", L]");
  if (!in.token_mask.defined() || in.token_mask.sizes() != in.tokens.sizes())
    throw std::invalid_argument("smolvla prefix: token_mask must have the shape of tokens " + shape_str(in.tokens));
  if (in.state.dim() != 2 || in.state.size(0) != B || in.state.size(1) != c.max_state_dim)
    throw std::invalid_argument("smolvla prefix: state has shape " + shape_str(in.state) + ", expected [" +
                                std::to_string(B) + ", " + std::to_string(c.max_state_dim) + "]");
  if (!in.camera_present.empty() && static_cast<std::int64_t>(in.camera_present.size()) != c.n_cameras)
    throw std::invalid_argument("smolvla prefix: camera_present has " + std::to_string(in.camera_present.size()) +
                                " entries, expected " + std::to_string(c.n_cameras));
  auto mask = in.token_mask.to(torch::kBool);
  if (B > 1 && !torch::equal(mask, mask.narrow(0, 0, 1).expand_as(mask)))
    throw std::invalid_argument("smolvla prefix: token_mask rows differ across the batch (the cache labels are shared)");
  const auto L = in.tokens.size(1);
  auto& tm = impl_->root->vlm->text_model;
  const auto ids = in.tokens.to(torch::kLong);
  if (L > 0 && (ids.min().item<std::int64_t>() < 0 || ids.max().item<std::int64_t>() >= c.text.vocab_size))
    throw std::invalid_argument("smolvla prefix: token ids outside [0, " + std::to_string(c.text.vocab_size) + ")");
  auto lang = tm->embed_tokens(ids) * std::sqrt(static_cast<double>(c.text.width));   // (B, L, E)
  auto state = impl_->root->state_proj(in.state.to(torch::kFloat)).unsqueeze(1);      // (B, 1, E)

  PrefixEmbedding out;
  out.embeddings = torch::cat({img, lang, state}, 1);
  const auto T = c.vision.tokens_per_camera();
  for (std::int64_t cam = 0; cam < c.n_cameras; ++cam) {
    const bool present = in.camera_present.empty() || in.camera_present[cam];
    for (std::int64_t i = 0; i < T; ++i) out.kinds.push_back(present ? TokenKind::kVisual : TokenKind::kPadding);
  }
  auto m0 = mask.narrow(0, 0, 1).reshape({L});
  auto acc = m0.accessor<bool, 1>();
  for (std::int64_t i = 0; i < L; ++i) out.kinds.push_back(acc[i] ? TokenKind::kLanguage : TokenKind::kPadding);
  out.kinds.push_back(TokenKind::kOther);
  return out;
}

at::Tensor VlmPrefix::attention_mask(const std::vector<TokenKind>& kinds) {
  const auto N = static_cast<std::int64_t>(kinds.size());
  std::vector<std::uint8_t> valid(N), is_state(N);
  for (std::int64_t i = 0; i < N; ++i) {
    valid[i] = kinds[i] != TokenKind::kPadding;
    is_state[i] = kinds[i] == TokenKind::kOther;
  }
  auto v = torch::from_blob(valid.data(), {N}, torch::kUInt8).to(torch::kBool);
  auto s = torch::from_blob(is_state.data(), {N}, torch::kUInt8).to(torch::kBool);
  // Row i may see column j when both are valid and j is not a state token unless i is one.
  auto pair_valid = v.unsqueeze(1) & v.unsqueeze(0);
  auto blocked = s.unsqueeze(0) & s.logical_not().unsqueeze(1);
  return pair_valid & blocked.logical_not();
}

at::Tensor VlmPrefix::position_ids(const std::vector<TokenKind>& kinds) { return common::valid_position_ids(kinds); }

PrefixOutput VlmPrefix::run(const PrefixEmbedding& e) {
  const auto& tc = impl_->config.text;
  const auto N = static_cast<std::int64_t>(e.kinds.size());
  if (e.embeddings.dim() != 3 || e.embeddings.size(1) != N || e.embeddings.size(2) != tc.width)
    throw std::invalid_argument("smolvla prefix: embeddings have shape " + shape_str(e.embeddings) + ", expected [B, " +
                                std::to_string(N) + ", " + std::to_string(tc.width) + "]");
  auto& tm = impl_->root->vlm->text_model;
  auto pass = common::prefix_pass(tm->typed, tm->norm, e.embeddings, attention_mask(e.kinds), tc.rope_base, tc.n_heads,
                                  tc.n_kv_heads, tc.head_dim, e.kinds);
  PrefixOutput out;
  out.cache = std::move(pass.cache);
  out.hidden = pass.hidden;
  out.pooled = pass.pooled;
  return out;
}

PrefixOutput VlmPrefix::forward(const PrefixInputs& inputs) { return run(embed(inputs)); }

}  // namespace smolvla
}  // namespace guard
