// The plain, torch-free configuration of a Pi0 policy (LeRobot "pi0" /
// openpi): the SigLIP vision tower, the PaliGemma projector, the Gemma prefix
// and the Gemma action expert, read from a checkpoint folder's config.json and
// tensor shapes (pi0/checkpoint.h). Facts: shared/notes/smolvla_pi0.md ("Pi0").
//
// Prefix layout (the KV cache GUARD probes): [camera 0 | ... | camera C-1 |
// language], T = (S / patch)^2 tokens per camera, L = tokenizer_max_length
// language slots, fully bidirectional among valid positions. The robot state
// is not in the prefix: it is the first token of the expert's suffix
// [state, a_0 .. a_{H-1}].
#pragma once

#include <cstdint>
#include <string>
#include <vector>

#include "guard/policies/smolvla/config.h"  // NormMode (torch-free)

namespace guard {
namespace pi0 {

using smolvla::NormMode;

// SigLIP vision tower (defaults: So400m/14 at 224).
struct SiglipConfig {
  std::int64_t image_size = 224;  // S
  std::int64_t patch_size = 14;
  std::int64_t width = 1152;      // Dv
  std::int64_t n_layers = 27;
  std::int64_t n_heads = 16;
  std::int64_t mlp_dim = 4304;
  double layer_norm_eps = 1e-6;

  // T: patches (= image tokens) per camera.
  std::int64_t n_patches() const { return (image_size / patch_size) * (image_size / patch_size); }
  std::vector<std::string> problems() const;
};

// A Gemma decoder stack (the prefix: Gemma 2B; the expert: Gemma 300M).
struct GemmaConfig {
  std::int64_t width = 2048;
  std::int64_t n_layers = 18;
  std::int64_t n_heads = 8;
  std::int64_t n_kv_heads = 1;
  std::int64_t head_dim = 256;
  std::int64_t mlp_dim = 16384;
  double rms_norm_eps = 1e-6;
  double rope_base = 10000.0;

  static GemmaConfig gemma_2b();
  static GemmaConfig gemma_300m();
  // Every problem, each prefixed by `what` ("text", "expert").
  std::vector<std::string> problems(const std::string& what) const;
};

// Everything that fixes a Pi0 model (defaults: lerobot/pi0_base with 3 cameras).
struct Pi0Config {
  SiglipConfig vision;
  GemmaConfig text = GemmaConfig::gemma_2b();
  GemmaConfig expert = GemmaConfig::gemma_300m();
  std::int64_t vocab_size = 257152;
  std::int64_t n_cameras = 3;              // C
  std::int64_t tokenizer_max_length = 48;  // L
  std::int64_t chunk_size = 50;            // H
  std::int64_t n_action_steps = 50;
  std::int64_t num_steps = 10;             // K Euler steps
  std::int64_t max_state_dim = 32;
  std::int64_t max_action_dim = 32;        // A
  std::int64_t state_dim = 32;             // real state size (<= max_state_dim)
  std::int64_t action_dim = 32;            // real action size (<= max_action_dim), the executed dims
  double min_period = 4e-3;
  double max_period = 4.0;
  std::vector<std::string> camera_keys{"observation.images.base_0_rgb", "observation.images.left_wrist_0_rgb",
                                       "observation.images.right_wrist_0_rgb"};
  std::string state_key = "observation.state";
  std::string action_key = "action";
  NormMode state_norm = NormMode::kMeanStd;
  NormMode action_norm = NormMode::kMeanStd;

  // The real dimensions with n_cameras cameras.
  static Pi0Config pi0_base(std::int64_t n_cameras = 3);
  // A tiny model for tests (2 cameras of 4 patches, widths 32 / 24, 2 layers).
  static Pi0Config tiny();
  // N = C * T + L.
  std::int64_t prefix_positions() const { return n_cameras * vision.n_patches() + tokenizer_max_length; }
  // Every problem, including prefix/expert consistency (layers, KV heads, head dim).
  std::vector<std::string> problems() const;
  // Throws std::invalid_argument listing every problem.
  void validate() const;
};

// Number of scalar parameters of a config (without building it): vision,
// projector, text (with the embedding table), expert, heads.
struct Pi0ParameterCount {
  std::int64_t vision = 0, projector = 0, text = 0, expert = 0, heads = 0;
  std::int64_t total() const { return vision + projector + text + expert + heads; }
};
Pi0ParameterCount pi0_parameter_count(const Pi0Config& config);

}  // namespace pi0
}  // namespace guard
