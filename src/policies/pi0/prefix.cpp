#include "guard/policies/pi0/prefix.h"

#include <ATen/CPUGeneratorImpl.h>
#include <torch/torch.h>

#include <cmath>
#include <stdexcept>

#include "policies/common/layers.h"
#include "policies/pi0/keys.h"

namespace guard {
namespace pi0 {

using common::shape_str;

namespace {

struct TextModelImpl : torch::nn::Module {
  TextModelImpl(const GemmaConfig& g, std::int64_t vocab) {
    embed_tokens = register_module("embed_tokens", torch::nn::Embedding(vocab, g.width));
    common::DecoderShape s{g.width, g.n_heads, g.n_kv_heads, g.head_dim, g.mlp_dim, g.rms_norm_eps, true,
                           common::Activation::kGeluTanh, 0};
    stack = register_module("stack", common::DecoderStack(s, g.n_layers));
  }
  torch::nn::Embedding embed_tokens{nullptr};
  common::DecoderStack stack{nullptr};
};
TORCH_MODULE(TextModel);

struct PrefixRootImpl : torch::nn::Module {
  explicit PrefixRootImpl(const Pi0Config& c) {
    vision = register_module("vision", common::SiglipVision(common::siglip_shape_of(c.vision)));
    projector = register_module("projector", torch::nn::Linear(c.vision.width, c.text.width));
    text = register_module("text", TextModel(c.text, c.vocab_size));
  }
  common::SiglipVision vision{nullptr};
  torch::nn::Linear projector{nullptr};
  TextModel text{nullptr};
};
TORCH_MODULE(PrefixRoot);

}  // namespace

struct Pi0Prefix::Impl {
  Pi0Config config;
  PrefixRoot root{nullptr};
};

Pi0Prefix::Pi0Prefix(const Pi0Config& config, std::uint64_t seed) : impl_(std::make_unique<Impl>()) {
  config.validate();
  impl_->config = config;
  impl_->root = PrefixRoot(config);
  auto gen = at::detail::createCPUGenerator(seed);
  common::init_uniform(*impl_->root->vision, gen, 1.0, 0.2);
  common::init_uniform(*impl_->root->projector, gen);
  common::init_uniform(*impl_->root->text, gen, 0.0, 0.2);
  common::set_requires_grad(*impl_->root, false);
}

Pi0Prefix::~Pi0Prefix() = default;

const Pi0Config& Pi0Prefix::config() const { return impl_->config; }
torch::nn::Module& Pi0Prefix::module() { return *impl_->root; }
void Pi0Prefix::set_trainable(bool trainable) { common::set_requires_grad(*impl_->root, trainable); }

std::vector<std::pair<std::string, at::Tensor>> Pi0Prefix::named_parameters() const {
  std::vector<std::pair<std::string, at::Tensor>> out;
  for (const auto& p : impl_->root->vision->named_parameters(true)) out.emplace_back(keys::kVision + p.key(), p.value());
  for (const auto& p : impl_->root->projector->named_parameters(true))
    out.emplace_back(keys::kProjector + p.key(), p.value());
  auto& tm = impl_->root->text;
  out.emplace_back(keys::kEmbedTokens, tm->embed_tokens->weight);
  for (const auto& p : tm->stack->named_parameters(true)) out.emplace_back(keys::kText + p.key(), p.value());
  return out;
}

std::int64_t Pi0Prefix::parameter_count() const {
  std::int64_t n = 0;
  for (auto& p : named_parameters()) n += p.second.numel();
  return n;
}

at::Tensor Pi0Prefix::embed_images(const at::Tensor& images) {
  const auto& c = impl_->config;
  const auto S = c.vision.image_size;
  if (!images.defined() || images.dim() != 5 || images.size(1) != c.n_cameras || images.size(2) != 3 ||
      images.size(3) != S || images.size(4) != S)
    throw std::invalid_argument("pi0 prefix: images have shape " +
                                (images.defined() ? shape_str(images.sizes()) : std::string("undefined")) +
                                ", expected [B, " + std::to_string(c.n_cameras) + ", 3, " + std::to_string(S) + ", " +
                                std::to_string(S) + "]");
  const auto B = images.size(0), C = images.size(1);
  auto x = impl_->root->vision->forward(images.reshape({B * C, 3, S, S}));  // (BC, T, Dv)
  x = impl_->root->projector(x);                                          // (BC, T, E), not scaled
  return x.reshape({B, C * x.size(1), c.text.width});
}

Pi0PrefixEmbedding Pi0Prefix::embed(const Pi0Inputs& in) {
  const auto& c = impl_->config;
  auto img = embed_images(in.images);
  const auto B = img.size(0);
  if (!in.tokens.defined() || in.tokens.dim() != 2 || in.tokens.size(0) != B)
    throw std::invalid_argument("pi0 prefix: tokens have shape " +
                                (in.tokens.defined() ? shape_str(in.tokens.sizes()) : std::string("undefined")) +
                                ", expected [" + std::to_string(B) + ", L]");
  if (!in.token_mask.defined() || in.token_mask.sizes() != in.tokens.sizes())
    throw std::invalid_argument("pi0 prefix: token_mask must have the shape of tokens " + shape_str(in.tokens.sizes()));
  if (!in.camera_present.empty() && static_cast<std::int64_t>(in.camera_present.size()) != c.n_cameras)
    throw std::invalid_argument("pi0 prefix: camera_present has " + std::to_string(in.camera_present.size()) +
                                " entries, expected " + std::to_string(c.n_cameras));
  auto mask = in.token_mask.to(torch::kBool);
  if (B > 1 && !torch::equal(mask, mask.narrow(0, 0, 1).expand_as(mask)))
    throw std::invalid_argument("pi0 prefix: token_mask rows differ across the batch (the cache labels are shared)");
  const auto L = in.tokens.size(1);
  const auto ids = in.tokens.to(torch::kLong);
  if (L > 0 && (ids.min().item<std::int64_t>() < 0 || ids.max().item<std::int64_t>() >= c.vocab_size))
    throw std::invalid_argument("pi0 prefix: token ids outside [0, " + std::to_string(c.vocab_size) + ")");
  auto lang = impl_->root->text->embed_tokens(ids) * std::sqrt(static_cast<double>(c.text.width));  // (B, L, E)

  Pi0PrefixEmbedding out;
  out.embeddings = torch::cat({img, lang}, 1);
  const auto T = c.vision.n_patches();
  for (std::int64_t cam = 0; cam < c.n_cameras; ++cam) {
    const bool present = in.camera_present.empty() || in.camera_present[cam];
    for (std::int64_t i = 0; i < T; ++i) out.kinds.push_back(present ? TokenKind::kVisual : TokenKind::kPadding);
  }
  auto m0 = mask.narrow(0, 0, 1).reshape({L}).contiguous();
  auto acc = m0.accessor<bool, 1>();
  for (std::int64_t i = 0; i < L; ++i) out.kinds.push_back(acc[i] ? TokenKind::kLanguage : TokenKind::kPadding);
  return out;
}

at::Tensor Pi0Prefix::attention_mask(const std::vector<TokenKind>& kinds) {
  const auto N = static_cast<std::int64_t>(kinds.size());
  std::vector<std::uint8_t> valid(N);
  for (std::int64_t i = 0; i < N; ++i) valid[i] = kinds[i] != TokenKind::kPadding;
  auto v = torch::from_blob(valid.data(), {N}, torch::kUInt8).to(torch::kBool);
  return v.unsqueeze(1) & v.unsqueeze(0);
}

at::Tensor Pi0Prefix::position_ids(const std::vector<TokenKind>& kinds) { return common::valid_position_ids(kinds); }

Pi0PrefixOutput Pi0Prefix::run(const Pi0PrefixEmbedding& e) {
  const auto& g = impl_->config.text;
  const auto N = static_cast<std::int64_t>(e.kinds.size());
  if (!e.embeddings.defined() || e.embeddings.dim() != 3 || e.embeddings.size(1) != N || e.embeddings.size(2) != g.width)
    throw std::invalid_argument("pi0 prefix: embeddings have shape " +
                                (e.embeddings.defined() ? shape_str(e.embeddings.sizes()) : std::string("undefined")) +
                                ", expected [B, " + std::to_string(N) + ", " + std::to_string(g.width) + "]");
  auto& stack = impl_->root->text->stack;
  auto pass = common::prefix_pass(stack->typed, stack->norm, e.embeddings.to(torch::kFloat), attention_mask(e.kinds),
                                  g.rope_base, g.n_heads, g.n_kv_heads, g.head_dim, e.kinds);
  Pi0PrefixOutput out;
  out.cache = std::move(pass.cache);
  out.hidden = pass.hidden;
  out.pooled = pass.pooled;
  return out;
}

Pi0PrefixOutput Pi0Prefix::forward(const Pi0Inputs& inputs) { return run(embed(inputs)); }

}  // namespace pi0
}  // namespace guard
