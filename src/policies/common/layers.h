// Private building blocks that the policies in C++ share (Pi0 and SmolVLA,
// whose src/policies/smolvla/layers.h names their Llama forms):
// RMSNorm in its Llama (w * x / rms) and Gemma ((1 + w) * x / rms) forms, the
// gated MLP (SiLU or tanh-GELU), Llama/Gemma attention projections and decoder
// layer modules, grouped-query attention with a boolean mask, rotate-half RoPE,
// the flow-matching sinusoidal time embedding, the SigLIP vision tower, and
// seeded initialisation. Dimension letters: B batch, S queries, N keys,
// Hq/Hkv query/KV heads, D head dim.
#pragma once

#include <torch/torch.h>

#include <cstdint>
#include <string>
#include <utility>
#include <vector>

#include "guard/core/kv_cache.h"  // TokenKind

namespace guard {
namespace common {

// RMSNorm, computed in float32: x / sqrt(mean(x^2) + eps) times w (Llama) or
// (1 + w) (Gemma, unit_offset true). No bias.
struct RmsNormImpl : torch::nn::Module {
  RmsNormImpl(std::int64_t dim, double eps, bool unit_offset);
  torch::Tensor forward(const torch::Tensor& x);  // (..., dim) -> (..., dim)
  torch::Tensor weight;                            // (dim)
  double eps;
  bool unit_offset;
};
TORCH_MODULE(RmsNorm);

// The activation of a gated MLP.
enum class Activation { kSilu, kGeluTanh };

// Gated MLP: down_proj(act(gate_proj(x)) * up_proj(x)), no biases.
struct GatedMlpImpl : torch::nn::Module {
  GatedMlpImpl(std::int64_t width, std::int64_t hidden, Activation act);
  torch::Tensor forward(const torch::Tensor& x);  // (..., width) -> (..., width)
  torch::nn::Linear gate_proj{nullptr}, up_proj{nullptr}, down_proj{nullptr};
  Activation act;
};
TORCH_MODULE(GatedMlp);

// Attention projections q/k/v/o_proj without biases; kv_in is k/v_proj's input width.
struct AttnProjImpl : torch::nn::Module {
  AttnProjImpl(std::int64_t width, std::int64_t n_heads, std::int64_t n_kv_heads, std::int64_t head_dim,
               std::int64_t kv_in);
  torch::nn::Linear q_proj{nullptr}, k_proj{nullptr}, v_proj{nullptr}, o_proj{nullptr};
};
TORCH_MODULE(AttnProj);

// Dimensions of one decoder layer.
struct DecoderShape {
  std::int64_t width = 0, n_heads = 0, n_kv_heads = 0, head_dim = 0, mlp_dim = 0;
  double eps = 1e-6;
  bool unit_offset_norm = true;          // Gemma: (1 + w)
  Activation act = Activation::kGeluTanh;  // Gemma: tanh-GELU
  std::int64_t kv_in = 0;                  // k/v_proj input width (0: width; SmolVLA's cross layers: the VLM KV width)
};

// One Llama/Gemma decoder layer's modules under HF names (self_attn, mlp,
// input_layernorm, post_attention_layernorm); the caller wires the attention.
struct DecoderLayerImpl : torch::nn::Module {
  explicit DecoderLayerImpl(const DecoderShape& s);
  AttnProj self_attn{nullptr};
  GatedMlp mlp{nullptr};
  RmsNorm input_layernorm{nullptr}, post_attention_layernorm{nullptr};
};
TORCH_MODULE(DecoderLayer);

// A stack of decoder layers ("layers.<i>") with a final "norm".
struct DecoderStackImpl : torch::nn::Module {
  DecoderStackImpl(const DecoderShape& s, std::int64_t n_layers);
  torch::nn::ModuleList layers{nullptr};
  std::vector<DecoderLayer> typed;
  RmsNorm norm{nullptr};
};
TORCH_MODULE(DecoderStack);

// Splits (B, S, heads * D) into (B, heads, S, D).
torch::Tensor split_heads(const torch::Tensor& x, std::int64_t heads, std::int64_t head_dim);

// Grouped-query attention in float32 with scale D^-1/2: q (B, Hq, S, D), k/v
// (B, Hkv, N, D), mask (S, N) bool (true = may attend) or undefined. Query head
// h uses KV head h / (Hq / Hkv). Returns (B, S, Hq * D); writes the
// probabilities (B, Hq, S, N) to *probs when probs is not null.
torch::Tensor gqa_attention(const torch::Tensor& q, const torch::Tensor& k, const torch::Tensor& v,
                            const torch::Tensor& mask, torch::Tensor* probs);

// cos and sin tables (S, D/2) of rotate-half RoPE at positions (S):
// angle(p, i) = p / base^(2i / D).
std::pair<torch::Tensor, torch::Tensor> rope_tables(const torch::Tensor& positions, std::int64_t head_dim, double base);
// Applies rotate-half RoPE with precomputed tables to x (..., S, D).
torch::Tensor rope_apply(const torch::Tensor& x, const torch::Tensor& cos, const torch::Tensor& sin);

// RoPE position ids of a prefix: the count of valid (non-padding) positions
// before each one (a padding position repeats its predecessor's id).
torch::Tensor valid_position_ids(const std::vector<TokenKind>& kinds);

// The prefix pass of a decoder stack (the VLM's text layers) over embeddings h
// (B, N, W) with RoPE at valid_position_ids(kinds): every layer's post-RoPE
// keys and values (B, Hkv, N, D) as the cache (labelled with kinds), the final
// norm's hidden state (B, N, W) and its mean over the valid positions (B, W).
struct PrefixPass {
  KVCache cache;
  torch::Tensor hidden, pooled;
};
PrefixPass prefix_pass(std::vector<DecoderLayer>& layers, RmsNorm& norm, torch::Tensor h, const torch::Tensor& mask,
                       double rope_base, std::int64_t n_heads, std::int64_t n_kv_heads, std::int64_t head_dim,
                       const std::vector<TokenKind>& kinds);

// The sinusoidal time embedding (B, W) of t (B): frac = linspace(0, 1, W/2),
// period = min (max/min)^frac, [sin(2 pi t / period), cos(2 pi t / period)];
// computed in float64, returned as float32.
torch::Tensor time_embedding(const torch::Tensor& t, std::int64_t width, double min_period, double max_period);

// SigLIP vision tower under HF names: embeddings.{patch_embedding (conv with
// bias, stride = patch), position_embedding (learned, P x Dv)},
// encoder.layers.<i>.{layer_norm1, self_attn.{q,k,v,out}_proj (with biases),
// layer_norm2, mlp.{fc1, fc2}} (pre-LN blocks, tanh-GELU), post_layernorm.
struct SiglipShape {
  std::int64_t image_size = 224, patch_size = 14, width = 1152, n_layers = 27, n_heads = 16, mlp_dim = 4304;
  double layer_norm_eps = 1e-6;
  std::int64_t n_patches() const { return (image_size / patch_size) * (image_size / patch_size); }
};
// The shape of either policy's vision config (SmolVLA's VisionConfig, Pi0's SiglipConfig: the
// same field names).
template <class VisionFields>
SiglipShape siglip_shape_of(const VisionFields& v) {
  SiglipShape s;
  s.image_size = v.image_size;
  s.patch_size = v.patch_size;
  s.width = v.width;
  s.n_layers = v.n_layers;
  s.n_heads = v.n_heads;
  s.mlp_dim = v.mlp_dim;
  s.layer_norm_eps = v.layer_norm_eps;
  return s;
}
struct SiglipVisionImpl : torch::nn::Module {
  explicit SiglipVisionImpl(const SiglipShape& s);
  // (B, 3, S, S) -> (B, P, Dv) after post_layernorm.
  torch::Tensor forward(const torch::Tensor& images);
  SiglipShape shape;
  torch::nn::Conv2d patch_embedding{nullptr};
  torch::nn::Embedding position_embedding{nullptr};
  struct Block {
    torch::nn::LayerNorm layer_norm1{nullptr}, layer_norm2{nullptr};
    torch::nn::Linear q_proj{nullptr}, k_proj{nullptr}, v_proj{nullptr}, out_proj{nullptr}, fc1{nullptr}, fc2{nullptr};
  };
  std::vector<Block> blocks;
  torch::nn::LayerNorm post_layernorm{nullptr};
};
TORCH_MODULE(SiglipVision);

// Re-initialises every parameter of `module` from `gen`: tensors of rank >= 2
// and the biases next to them uniform in +-1/sqrt(fan_in) (fan_in = the
// product of the trailing dims); other 1-D tensors (norm scales and shifts)
// are set to `norm_weight` plus uniform noise of half-width `norm_jitter`
// (names ending in "bias": `0` plus that noise).
void init_uniform(torch::nn::Module& module, at::Generator& gen, double norm_weight = 1.0, double norm_jitter = 0.0);

// Sets requires_grad on every parameter of `module`.
void set_requires_grad(torch::nn::Module& module, bool value);

// "[a, b, c]".
std::string shape_str(at::IntArrayRef sizes);

}  // namespace common
}  // namespace guard
