#include "guard/policies/pi0/flops.h"

namespace guard {
namespace pi0 {

namespace {

// Multiply-adds of one Gemma layer: q queries of width `width`, kv_tokens
// projected to keys/values, attending n_keys keys.
double gemma_layer_macs(const GemmaConfig& g, double q, double kv_tokens, double n_keys) {
  const double qw = static_cast<double>(g.n_heads * g.head_dim), kvw = static_cast<double>(g.n_kv_heads * g.head_dim);
  return q * g.width * qw * 2          // q_proj, o_proj
         + kv_tokens * g.width * kvw * 2  // k_proj, v_proj
         + 2 * q * n_keys * qw           // QK^T, PV over the query heads
         + 3 * q * g.width * g.mlp_dim;  // gated MLP
}

}  // namespace

FlopCount pi0_flops(const Pi0Config& c, std::int64_t n_language, std::int64_t grad_steps, std::int64_t probe_batch) {
  FlopCount f;
  const auto& v = c.vision;
  const double P = static_cast<double>(v.n_patches()), Dv = static_cast<double>(v.width);
  const double vit_layer = 4 * P * Dv * Dv + 2 * P * P * Dv + 2 * P * Dv * v.mlp_dim;
  const double vit = P * Dv * 3.0 * v.patch_size * v.patch_size + v.n_layers * vit_layer;
  const double projector = P * Dv * c.text.width;
  f.vision = 2 * c.n_cameras * (vit + projector);

  const double L = static_cast<double>(n_language < 0 ? c.tokenizer_max_length : n_language);
  const double N = c.n_cameras * P + L;
  f.prefix_positions = static_cast<std::int64_t>(N);
  f.prefix = 2 * c.text.n_layers * gemma_layer_macs(c.text, N, N, N);

  const auto& e = c.expert;
  const double H = static_cast<double>(c.chunk_size), S = H + 1, W = static_cast<double>(e.width);
  const double A = static_cast<double>(c.max_action_dim);
  const double heads = c.max_state_dim * W + H * (A * W + 2 * W * W + W * W + W * A);  // state, action in, time MLP, out
  double step = heads + e.n_layers * gemma_layer_macs(e, S, S, N + S);
  // Backward to the cache only (frozen weights): every linear once, every attention product twice;
  // nothing flows into the state or x_t projections.
  const double qw = static_cast<double>(e.n_heads * e.head_dim);
  double back = heads - c.max_state_dim * W - H * A * W +
                e.n_layers * (gemma_layer_macs(e, S, S, N + S) + 2 * S * (N + S) * qw);
  f.expert_step = 2 * step;
  f.n_steps = c.num_steps;
  f.saliency_backward = 2 * back * static_cast<double>(grad_steps == 0 ? c.num_steps : grad_steps);
  f.probe = static_cast<double>(probe_batch) * f.expert_step;
  return f;
}

}  // namespace pi0
}  // namespace guard
