// The plain, torch-free configuration of a SmolVLA policy: the vision, text,
// prefix and action-expert dimensions, the whole-policy config that LeRobot's
// config.json describes, and the normaliser's modes and statistics as numbers.
// Nothing here includes libtorch, so the checkpoint-folder parser
// (checkpoint_config.h) and its fuzz target build without it; the modules that
// use these structs (vlm.h, expert.h, normalizer.h, policy.h) include this file.
#pragma once

#include <cstdint>
#include <map>
#include <string>
#include <utility>
#include <vector>

namespace guard {
namespace smolvla {

// ---- VLM prefix ----

// Vision tower and connector dimensions (defaults: SmolVLM2-500M).
struct VisionConfig {
  std::int64_t image_size = 512;    // S, square input side
  std::int64_t patch_size = 16;     // patch side (S / patch_size patches per row)
  std::int64_t width = 768;         // ViT width
  std::int64_t n_layers = 12;       // ViT blocks
  std::int64_t n_heads = 12;        // ViT attention heads
  std::int64_t mlp_dim = 3072;      // ViT MLP hidden width (tanh-GELU)
  double layer_norm_eps = 1e-6;     // LayerNorm epsilon (UNCERTAIN in the notes)
  std::int64_t scale_factor = 4;    // pixel-shuffle factor: T = (S/patch)^2 / scale^2 tokens per camera

  // Patches per image.
  std::int64_t n_patches() const { return (image_size / patch_size) * (image_size / patch_size); }
  // Tokens per camera after the connector (T).
  std::int64_t tokens_per_camera() const { return n_patches() / (scale_factor * scale_factor); }
  // Every problem with the values (empty when valid).
  std::vector<std::string> problems() const;
};

// Text model dimensions (defaults: SmolLM2 inside SmolVLM2-500M, 16 of 32 layers kept).
struct TextConfig {
  std::int64_t width = 960;         // E
  std::int64_t n_layers = 16;       // num_vlm_layers kept
  std::int64_t n_heads = 15;
  std::int64_t n_kv_heads = 5;
  std::int64_t head_dim = 64;
  std::int64_t mlp_dim = 2560;
  std::int64_t vocab_size = 49280;
  double rms_norm_eps = 1e-5;       // (UNCERTAIN in the notes)
  double rope_base = 10000.0;

  // Every problem with the values (empty when valid).
  std::vector<std::string> problems() const;
};

// What the prefix needs besides weights.
struct PrefixConfig {
  VisionConfig vision;
  TextConfig text;
  std::int64_t n_cameras = 2;       // C
  std::int64_t max_state_dim = 32;  // state zero-padded to this

  // Every problem, including cross-field consistency.
  std::vector<std::string> problems() const;
  // Throws std::invalid_argument listing every problem.
  void validate() const;
};

// ---- action expert ----

// Dimensions of the action expert. Defaults are lerobot/smolvla_base's.
struct ExpertConfig {
  std::int64_t n_layers = 16;               // expert layers; layer i reads cache layer i
  std::int64_t width = 720;                 // W = 0.75 x the VLM width 960
  std::int64_t n_heads = 15;                // Hq query heads
  std::int64_t n_kv_heads = 5;              // Hkv key/value heads (expert and VLM cache alike)
  std::int64_t head_dim = 64;               // D
  std::int64_t mlp_dim = 2048;              // SiLU-gated MLP hidden width
  std::int64_t self_attn_every_n_layers = 2;  // layer i is self-attention when i % n == 0, else cross
  std::int64_t chunk_size = 50;             // H action tokens per chunk
  std::int64_t max_action_dim = 32;         // A (actions zero-padded to this)
  std::int64_t executed_action_dim = 0;     // leading dims the policy executes, 1..A (0 = all A; SmolVLA sets its action_dim)
  double rms_norm_eps = 1e-5;               // RMSNorm epsilon (SmolLM2's; UNCERTAIN in the notes)
  double rope_base = 10000.0;               // RoPE max wavelength
  double min_period = 4e-3;                 // sinusoidal time embedding, smallest period
  double max_period = 4.0;                  // sinusoidal time embedding, largest period

  // True when expert layer `layer` is a self-attention layer.
  bool is_self_attn_layer(std::int64_t layer) const;
  // Every problem with the values (empty when valid).
  std::vector<std::string> problems() const;
  // Throws std::invalid_argument listing every problem.
  void validate() const;
};

// ---- normalisation (LeRobot's normalizer/unnormalizer processor steps) ----

// How a feature is normalised.
enum class NormMode { kIdentity, kMeanStd, kMinMax, kQuantiles };

// Parses "IDENTITY", "MEAN_STD", "MIN_MAX", "QUANTILES"; throws std::invalid_argument naming `where` otherwise.
NormMode parse_norm_mode(const std::string& s, const std::string& where);
// The LeRobot spelling of a mode.
const char* norm_mode_name(NormMode mode);
// The two statistics a mode reads ("mean"/"std", "min"/"max", "q01"/"q99"); nulls for IDENTITY.
std::pair<const char*, const char*> norm_stat_names(NormMode mode);

// Statistics and mode of one feature.
struct FeatureStats {
  NormMode mode = NormMode::kIdentity;
  std::map<std::string, std::vector<float>> stats;  // "mean", "std", "min", "max", "q01", "q99" -> (dim)
};

// The numbers of a normaliser (what the processor files hold); Normalizer
// (normalizer.h) adds the tensor operations.
struct NormalizerStats {
  std::map<std::string, FeatureStats> features;
  double eps = 1e-8;  // added to std / range

  // Every problem (missing statistics for a mode, size mismatches, non-finite values,
  // a std or range that is not positive).
  std::vector<std::string> problems() const;
  // Flat "<feature>.<stat>" map as stored in LeRobot's state files.
  std::map<std::string, std::vector<float>> flat() const;
};

// ---- the whole policy ----

// Everything that fixes a SmolVLA model (defaults: lerobot/smolvla_base with 2 cameras).
struct SmolVLAConfig {
  PrefixConfig prefix;                  // vision, text, cameras, max_state_dim
  ExpertConfig expert;                  // action expert (n_layers = prefix.text.n_layers)
  std::int64_t num_steps = 10;          // K Euler steps
  std::int64_t n_action_steps = 50;     // actions executed per chunk
  std::int64_t tokenizer_max_length = 48;  // language tokens (right-padded)
  std::int64_t state_dim = 6;           // real state size (<= max_state_dim)
  std::int64_t action_dim = 6;          // real action size (<= expert.max_action_dim)
  std::vector<std::string> camera_keys{"observation.images.camera1", "observation.images.camera2"};
  std::string state_key = "observation.state";
  std::string action_key = "action";
  NormMode state_norm = NormMode::kMeanStd;
  NormMode action_norm = NormMode::kMeanStd;

  // The real SmolVLA dimensions with `n_cameras` cameras.
  static SmolVLAConfig smolvla_base(std::int64_t n_cameras = 2);
  // A tiny model for tests and the simulated benchmark's small policy.
  static SmolVLAConfig tiny();
  // Every problem, including consistency between prefix and expert.
  std::vector<std::string> problems() const;
  // Throws std::invalid_argument listing every problem.
  void validate() const;
};

// One block of the prefix (vlm.h: [camera 0 | ... | camera C-1 | language | state]):
// kind "visual" (feature = camera_keys[c], the c-th VISUAL input feature of
// config.json in the file's order), "language" or "state" (feature = state_key);
// positions [begin, end) of the cache.
struct PrefixBlock {
  std::string kind;
  std::string feature;
  std::int64_t begin = 0, end = 0;
};
// The prefix blocks of a config, in cache order.
std::vector<PrefixBlock> prefix_layout(const SmolVLAConfig& config);

}  // namespace smolvla
}  // namespace guard
