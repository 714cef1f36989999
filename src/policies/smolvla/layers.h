// SmolVLA's building blocks (private): the Llama-style pieces of SmolLM2 and the
// expert, which are the shared ones of src/policies/common/layers.h in their
// Llama form (RMSNorm w * x / rms, SiLU-gated MLP, bias-free attention
// projections, grouped-query attention, rotate-half RoPE, seeded init), so
// SmolVLA and Pi0 run the same code.
#pragma once

#include <torch/torch.h>

#include <cstdint>

#include "policies/common/layers.h"

namespace guard {
namespace smolvla {
namespace detail {

using RmsNorm = common::RmsNorm;
using LlamaLayer = common::DecoderLayer;  // self_attn.{q,k,v,o}_proj, mlp.{gate,up,down}_proj, the two norms

// RMSNorm in its Llama form: w * x / rms (w initialised to 1).
inline RmsNorm llama_norm(std::int64_t dim, double eps) { return RmsNorm(dim, eps, /*unit_offset=*/false); }

// A SmolLM2 / SmolVLA-expert decoder layer; kv_in is k/v_proj's input width
// (the VLM's KV width in the expert's cross-attention layers).
inline LlamaLayer llama_layer(std::int64_t width, std::int64_t n_heads, std::int64_t n_kv_heads, std::int64_t head_dim,
                              std::int64_t kv_in, std::int64_t mlp_dim, double eps) {
  common::DecoderShape s;
  s.width = width;
  s.n_heads = n_heads;
  s.n_kv_heads = n_kv_heads;
  s.head_dim = head_dim;
  s.mlp_dim = mlp_dim;
  s.eps = eps;
  s.unit_offset_norm = false;
  s.act = common::Activation::kSilu;
  s.kv_in = kv_in;
  return LlamaLayer(s);
}

using common::gqa_attention;
using common::rope_apply;
using common::rope_tables;
using common::set_requires_grad;
using common::split_heads;

// Uniform +-1/sqrt(fan_in) for weights and their biases, 1 for norm scales, 0 for norm shifts.
inline void init_uniform(torch::nn::Module& module, at::Generator& gen) { common::init_uniform(module, gen); }

}  // namespace detail
}  // namespace smolvla
}  // namespace guard
