#include "guard/policies/pi0/config.h"

#include <stdexcept>

namespace guard {
namespace pi0 {

namespace {
void positive(std::vector<std::string>& out, const std::string& name, std::int64_t v) {
  if (v <= 0) out.push_back(name + " = " + std::to_string(v) + ", expected > 0");
}
}  // namespace

std::vector<std::string> SiglipConfig::problems() const {
  std::vector<std::string> p;
  positive(p, "vision.image_size", image_size);
  positive(p, "vision.patch_size", patch_size);
  positive(p, "vision.width", width);
  positive(p, "vision.n_layers", n_layers);
  positive(p, "vision.n_heads", n_heads);
  positive(p, "vision.mlp_dim", mlp_dim);
  if (patch_size > 0 && image_size % patch_size != 0)
    p.push_back("vision.image_size " + std::to_string(image_size) + " is not a multiple of patch_size " +
                std::to_string(patch_size));
  if (n_heads > 0 && width % n_heads != 0)
    p.push_back("vision.width " + std::to_string(width) + " is not a multiple of n_heads " + std::to_string(n_heads));
  if (!(layer_norm_eps > 0)) p.push_back("vision.layer_norm_eps must be > 0");
  return p;
}

GemmaConfig GemmaConfig::gemma_2b() { return GemmaConfig{}; }

GemmaConfig GemmaConfig::gemma_300m() {
  GemmaConfig g;
  g.width = 1024;
  g.mlp_dim = 4096;
  return g;
}

std::vector<std::string> GemmaConfig::problems(const std::string& what) const {
  std::vector<std::string> p;
  positive(p, what + ".width", width);
  positive(p, what + ".n_layers", n_layers);
  positive(p, what + ".n_heads", n_heads);
  positive(p, what + ".n_kv_heads", n_kv_heads);
  positive(p, what + ".head_dim", head_dim);
  positive(p, what + ".mlp_dim", mlp_dim);
  if (n_kv_heads > 0 && n_heads % n_kv_heads != 0)
    p.push_back(what + ".n_heads " + std::to_string(n_heads) + " is not a multiple of n_kv_heads " +
                std::to_string(n_kv_heads));
  if (head_dim % 2 != 0) p.push_back(what + ".head_dim " + std::to_string(head_dim) + " must be even (RoPE)");
  if (!(rms_norm_eps > 0)) p.push_back(what + ".rms_norm_eps must be > 0");
  if (!(rope_base > 1)) p.push_back(what + ".rope_base must be > 1");
  return p;
}

Pi0Config Pi0Config::pi0_base(std::int64_t n_cameras) {
  Pi0Config c;
  c.n_cameras = n_cameras;
  c.camera_keys.resize(static_cast<std::size_t>(n_cameras));
  for (std::int64_t i = 3; i < n_cameras; ++i) c.camera_keys[i] = "observation.images.camera" + std::to_string(i);
  return c;
}

Pi0Config Pi0Config::tiny() {
  Pi0Config c;
  c.vision = SiglipConfig{};
  c.vision.image_size = 16;
  c.vision.patch_size = 8;   // 4 patches per camera
  c.vision.width = 24;
  c.vision.n_layers = 2;
  c.vision.n_heads = 2;
  c.vision.mlp_dim = 40;
  c.text.width = 32;
  c.text.n_layers = 2;
  c.text.n_heads = 4;
  c.text.n_kv_heads = 1;
  c.text.head_dim = 8;
  c.text.mlp_dim = 48;
  c.expert = c.text;
  c.expert.width = 24;
  c.expert.n_heads = 2;
  c.expert.mlp_dim = 40;
  c.vocab_size = 64;
  c.n_cameras = 2;
  c.camera_keys = {"observation.images.base_0_rgb", "observation.images.left_wrist_0_rgb"};
  c.tokenizer_max_length = 6;
  c.chunk_size = 5;
  c.n_action_steps = 5;
  c.max_state_dim = 8;
  c.max_action_dim = 6;
  c.state_dim = 5;
  c.action_dim = 4;
  return c;
}

std::vector<std::string> Pi0Config::problems() const {
  auto p = vision.problems();
  for (auto& s : text.problems("text")) p.push_back(s);
  for (auto& s : expert.problems("expert")) p.push_back(s);
  positive(p, "vocab_size", vocab_size);
  positive(p, "n_cameras", n_cameras);
  positive(p, "tokenizer_max_length", tokenizer_max_length);
  positive(p, "chunk_size", chunk_size);
  positive(p, "n_action_steps", n_action_steps);
  positive(p, "num_steps", num_steps);
  positive(p, "max_state_dim", max_state_dim);
  positive(p, "max_action_dim", max_action_dim);
  positive(p, "state_dim", state_dim);
  positive(p, "action_dim", action_dim);
  if (n_action_steps > chunk_size)
    p.push_back("n_action_steps " + std::to_string(n_action_steps) + " exceeds chunk_size " + std::to_string(chunk_size));
  if (state_dim > max_state_dim)
    p.push_back("state_dim " + std::to_string(state_dim) + " exceeds max_state_dim " + std::to_string(max_state_dim));
  if (action_dim > max_action_dim)
    p.push_back("action_dim " + std::to_string(action_dim) + " exceeds max_action_dim " + std::to_string(max_action_dim));
  if (static_cast<std::int64_t>(camera_keys.size()) != n_cameras)
    p.push_back("camera_keys has " + std::to_string(camera_keys.size()) + " entries, n_cameras is " +
                std::to_string(n_cameras));
  // The expert's layer l attends to the prefix layer-l K/V jointly with its own: same depth, KV heads, head dim.
  if (expert.n_layers != text.n_layers)
    p.push_back("expert.n_layers " + std::to_string(expert.n_layers) + " differs from text.n_layers " +
                std::to_string(text.n_layers) + " (expert layer l reads prefix layer l)");
  if (expert.n_kv_heads != text.n_kv_heads)
    p.push_back("expert.n_kv_heads " + std::to_string(expert.n_kv_heads) + " differs from text.n_kv_heads " +
                std::to_string(text.n_kv_heads) + " (joint prefix+suffix keys)");
  if (expert.head_dim != text.head_dim)
    p.push_back("expert.head_dim " + std::to_string(expert.head_dim) + " differs from text.head_dim " +
                std::to_string(text.head_dim) + " (joint prefix+suffix keys)");
  if (!(min_period > 0) || !(max_period > min_period)) p.push_back("expected 0 < min_period < max_period");
  if (expert.width % 2 != 0) p.push_back("expert.width must be even (sinusoidal time embedding)");
  return p;
}

void Pi0Config::validate() const {
  const auto p = problems();
  if (p.empty()) return;
  std::string msg = "invalid Pi0 config: " + p[0];
  for (std::size_t i = 1; i < p.size(); ++i) msg += "; " + p[i];
  throw std::invalid_argument(msg);
}

namespace {
std::int64_t gemma_layer_params(const GemmaConfig& g) {
  const auto q = g.n_heads * g.head_dim, kv = g.n_kv_heads * g.head_dim;
  return g.width * q * 2 + g.width * kv * 2 + 3 * g.width * g.mlp_dim + 2 * g.width;
}
}  // namespace

Pi0ParameterCount pi0_parameter_count(const Pi0Config& c) {
  Pi0ParameterCount n;
  const auto& v = c.vision;
  const auto layer = 4 * (v.width * v.width + v.width) + 2 * v.width * v.mlp_dim + v.mlp_dim + v.width + 4 * v.width;
  n.vision = v.width * 3 * v.patch_size * v.patch_size + v.width + v.n_patches() * v.width + v.n_layers * layer +
             2 * v.width;
  n.projector = v.width * c.text.width + c.text.width;
  n.text = c.vocab_size * c.text.width + c.text.n_layers * gemma_layer_params(c.text) + c.text.width;
  n.expert = c.expert.n_layers * gemma_layer_params(c.expert) + c.expert.width;
  const auto W = c.expert.width;
  n.heads = (c.max_state_dim * W + W) + (c.max_action_dim * W + W) + (W * c.max_action_dim + c.max_action_dim) +
            (2 * W * W + W) + (W * W + W);
  return n;
}

}  // namespace pi0
}  // namespace guard
