// Private building blocks shared by the SmolVLA VLM prefix and action expert:
// RMSNorm, the Llama SiLU-gated MLP and attention projections, grouped-query
// attention with a boolean mask, rotate-half RoPE tables, seeded init.
#pragma once

#include <torch/torch.h>

#include <cstdint>
#include <string>
#include <vector>

namespace guard {
namespace smolvla {
namespace detail {

// Llama RMSNorm: weight * x / sqrt(mean(x^2) + eps), no bias.
struct RmsNormImpl : torch::nn::Module {
  RmsNormImpl(std::int64_t dim, double eps);
  torch::Tensor forward(const torch::Tensor& x);  // (..., dim) -> (..., dim)
  torch::Tensor weight;                            // (dim)
  double eps;
};
TORCH_MODULE(RmsNorm);

// Llama MLP: down_proj(silu(gate_proj(x)) * up_proj(x)), no biases.
struct LlamaMlpImpl : torch::nn::Module {
  LlamaMlpImpl(std::int64_t width, std::int64_t hidden);
  torch::Tensor forward(const torch::Tensor& x);  // (..., width) -> (..., width)
  torch::nn::Linear gate_proj{nullptr}, up_proj{nullptr}, down_proj{nullptr};
};
TORCH_MODULE(LlamaMlp);

// Llama attention projections (no biases); kv_in is the input width of k/v_proj
// (the layer width, or the VLM KV width for SmolVLA's cross-attention layers).
struct LlamaAttnImpl : torch::nn::Module {
  LlamaAttnImpl(std::int64_t width, std::int64_t n_heads, std::int64_t n_kv_heads, std::int64_t head_dim,
                std::int64_t kv_in);
  torch::nn::Linear q_proj{nullptr}, k_proj{nullptr}, v_proj{nullptr}, o_proj{nullptr};
};
TORCH_MODULE(LlamaAttn);

// One Llama decoder layer's modules (the forward pass lives with the caller,
// because the VLM and the expert wire attention differently).
struct LlamaLayerImpl : torch::nn::Module {
  LlamaLayerImpl(std::int64_t width, std::int64_t n_heads, std::int64_t n_kv_heads, std::int64_t head_dim,
                 std::int64_t kv_in, std::int64_t mlp_dim, double eps);
  LlamaAttn self_attn{nullptr};
  LlamaMlp mlp{nullptr};
  RmsNorm input_layernorm{nullptr}, post_attention_layernorm{nullptr};
};
TORCH_MODULE(LlamaLayer);

// Splits (B, S, heads * D) into (B, heads, S, D).
torch::Tensor split_heads(const torch::Tensor& x, std::int64_t heads, std::int64_t head_dim);

// Grouped-query attention in float32: q (B, Hq, S, D), k/v (B, Hkv, N, D),
// mask (S, N) bool (true = may attend) or undefined. Query head h uses KV head
// h / (Hq / Hkv). Returns (B, S, Hq * D); writes the probabilities
// (B, Hq, S, N) to *probs when probs is not null.
torch::Tensor gqa_attention(const torch::Tensor& q, const torch::Tensor& k, const torch::Tensor& v,
                            const torch::Tensor& mask, torch::Tensor* probs);

// cos and sin tables (S, D/2) for rotate-half RoPE at positions (S).
std::pair<torch::Tensor, torch::Tensor> rope_tables(const torch::Tensor& positions, std::int64_t head_dim,
                                                    double base);
// Applies rotate-half RoPE with precomputed tables to x (..., S, D).
torch::Tensor rope_apply(const torch::Tensor& x, const torch::Tensor& cos, const torch::Tensor& sin);

// Re-initialises every parameter of `module` from `gen`: parameters whose
// name ends in "norm.weight" or "layernorm.weight"/"layer_norm*.weight" -> 1,
// LayerNorm biases -> 0, everything else uniform in +-1/sqrt(fan_in) with
// fan_in the weight's second dimension (product of the trailing dims).
void init_uniform(torch::nn::Module& module, at::Generator& gen);

// Sets requires_grad on every parameter of `module`.
void set_requires_grad(torch::nn::Module& module, bool value);

}  // namespace detail
}  // namespace smolvla
}  // namespace guard
