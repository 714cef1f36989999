#include "guard/policies/smolvla/flops.h"

#include "guard/policies/pi0/config.h"
#include "guard/policies/pi0/flops.h"

#include <cstdio>

namespace guard {
namespace smolvla {

namespace {

// Multiply-adds of the pieces; every count below is in MACs and doubled at the end.
double vit_macs(double tokens, double width, double mlp, double layers, double patch_in) {
  const double patch = tokens * width * patch_in;
  const double per_layer = 4 * tokens * width * width    // q, k, v, out projections
                           + 2 * tokens * tokens * width  // QK^T and PV
                           + 2 * tokens * width * mlp;    // fc1, fc2
  return patch + layers * per_layer;
}

// A Llama/Gemma layer over `q` query tokens attending `kv` keys, with the k/v
// projections applied to `kv_proj_tokens` inputs of width kv_in.
struct LayerShape {
  double width, q_width, kv_width, mlp, gated;  // gated: 3 MLP matrices, else 2
};

double layer_macs(const LayerShape& s, double q, double kv, double kv_proj_tokens, double kv_in) {
  return q * s.width * s.q_width * 2                 // q_proj, o_proj
         + kv_proj_tokens * kv_in * s.kv_width * 2   // k_proj, v_proj
         + 2 * q * kv * s.q_width                    // QK^T and PV over all query heads
         + (s.gated ? 3 : 2) * q * s.width * s.mlp;  // MLP
}

// Backward to the inputs only (weights frozen): each linear costs its forward
// MACs once (input gradient), each attention product twice (both operands).
double layer_backward_macs(const LayerShape& s, double q, double kv, double kv_proj_tokens, double kv_in) {
  return layer_macs(s, q, kv, kv_proj_tokens, kv_in) + 2 * q * kv * s.q_width;
}

}  // namespace

FlopCount smolvla_flops(const SmolVLAConfig& c, std::int64_t n_language, std::int64_t grad_steps,
                        std::int64_t probe_batch) {
  FlopCount f;
  const auto& v = c.prefix.vision;
  const auto& t = c.prefix.text;
  const auto& e = c.expert;
  const double cams = static_cast<double>(c.prefix.n_cameras);
  const double T = static_cast<double>(v.tokens_per_camera());
  const double vit = vit_macs(static_cast<double>(v.n_patches()), v.width, v.mlp_dim, v.n_layers,
                              3.0 * v.patch_size * v.patch_size);
  const double connector = T * (v.width * v.scale_factor * v.scale_factor) * t.width;
  f.vision = 2 * cams * (vit + connector);

  const double N = cams * T + n_language + 1;
  f.prefix_positions = static_cast<std::int64_t>(N);
  const LayerShape text{double(t.width), double(t.n_heads * t.head_dim), double(t.n_kv_heads * t.head_dim),
                        double(t.mlp_dim), 1};
  f.prefix = 2 * t.n_layers * layer_macs(text, N, N, N, t.width) + 2 * (c.prefix.max_state_dim * t.width);

  const double H = static_cast<double>(e.chunk_size);
  const double W = static_cast<double>(e.width);
  const double A = static_cast<double>(e.max_action_dim);
  const LayerShape ex{W, double(e.n_heads * e.head_dim), double(e.n_kv_heads * e.head_dim), double(e.mlp_dim), 1};
  const double kvw = e.n_kv_heads * e.head_dim;
  double step = H * (A * W + 2 * W * W + W * W + W * A);  // action_in, time MLP in (2W->W) and out, action_out
  double back = step - H * A * W;                          // no gradient needed into x_t's projection input
  for (std::int64_t l = 0; l < e.n_layers; ++l) {
    if (e.is_self_attn_layer(l)) {
      step += layer_macs(ex, H, N + H, H, W);
      back += layer_backward_macs(ex, H, N + H, H, W);
    } else {
      step += layer_macs(ex, H, N, N, kvw);
      back += layer_backward_macs(ex, H, N, N, kvw);
    }
  }
  f.expert_step = 2 * step;
  f.n_steps = c.num_steps;
  const double gs = static_cast<double>(grad_steps == 0 ? c.num_steps : grad_steps);
  f.saliency_backward = 2 * back * gs;
  f.probe = static_cast<double>(probe_batch) * f.expert_step;
  return f;
}

FlopCount pi0_flops(std::int64_t n_cameras, std::int64_t n_language, std::int64_t grad_steps, std::int64_t probe_batch) {
  // One count for Pi0: the one of its C++ implementation, at lerobot/pi0_base's dimensions.
  return pi0::pi0_flops(pi0::Pi0Config::pi0_base(n_cameras), n_language, grad_steps, probe_batch);
}

std::string describe(const FlopCount& f) {
  char buf[512];
  std::snprintf(buf, sizeof(buf),
                "vision %.1f GF, prefix %.1f GF (N = %lld), expert %.2f GF/step x %lld, generation %.4f TF; "
                "GUARD: saliency backward %.1f GF, probe %.1f GF, with GUARD %.4f TF (ratio %.3f)",
                f.vision / 1e9, f.prefix / 1e9, static_cast<long long>(f.prefix_positions), f.expert_step / 1e9,
                static_cast<long long>(f.n_steps), f.generation() / 1e12, f.saliency_backward / 1e9, f.probe / 1e9,
                f.with_guard() / 1e12, f.ratio());
  return buf;
}

}  // namespace smolvla
}  // namespace guard
