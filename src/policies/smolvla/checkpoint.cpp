#include "guard/policies/smolvla/checkpoint.h"

#include <nlohmann/json.hpp>
#include <torch/torch.h>

#include <algorithm>
#include <cmath>
#include <filesystem>
#include <fstream>
#include <set>
#include <sstream>
#include <stdexcept>

#include "guard/io/safetensors.h"
#include "guard/policies/tensor_io.h"

namespace guard {
namespace smolvla {

namespace fs = std::filesystem;
using json = nlohmann::json;

namespace {

const std::string kVlm = "model.vlm_with_expert.vlm.model.";
const std::string kExpert = "model.vlm_with_expert.lm_expert.";

[[noreturn]] void fail(const std::string& file, const std::string& msg) { throw std::runtime_error(file + ": " + msg); }

std::string shape_str(const std::vector<std::int64_t>& s) {
  std::ostringstream os;
  os << "[";
  for (std::size_t i = 0; i < s.size(); ++i) os << (i ? ", " : "") << s[i];
  os << "]";
  return os.str();
}

// Keys as LeRobot writes them: always with the leading "model.".
std::string canonical(const std::string& key) { return key.rfind("model.", 0) == 0 ? key : "model." + key; }

json read_json(const fs::path& path) {
  std::ifstream f(path);
  if (!f) fail(path.string(), "cannot open the file");
  try {
    return json::parse(f);
  } catch (const std::exception& e) {
    fail(path.string(), std::string("not valid JSON (") + e.what() + ")");
  }
}

template <class T>
T field_or(const json& j, const char* name, T fallback, const std::string& file) {
  if (!j.contains(name) || j[name].is_null()) return fallback;
  try {
    return j[name].get<T>();
  } catch (const std::exception&) {
    fail(file, std::string("field '") + name + "' has the wrong type (" + j[name].dump() + ")");
  }
}

std::int64_t count_layers(const std::map<std::string, io::StEntry>& h, const std::string& prefix, const std::string& leaf) {
  std::int64_t n = 0;
  while (h.count(prefix + std::to_string(n) + "." + leaf)) ++n;
  return n;
}

const io::StEntry& need(const std::map<std::string, io::StEntry>& h, const std::string& key, std::size_t rank,
                        const std::string& file) {
  auto it = h.find(key);
  if (it == h.end()) fail(file, "missing tensor '" + key + "'");
  if (it->second.shape.size() != rank)
    fail(file, "tensor '" + key + "' has shape " + shape_str(it->second.shape) + ", expected rank " + std::to_string(rank));
  return it->second;
}

// A positive integer from the safetensors metadata (checked before anything divides by it).
std::int64_t meta_int(const std::map<std::string, std::string>& m, const std::string& key, std::int64_t fallback,
                      const std::string& file) {
  auto it = m.find(key);
  if (it == m.end()) return fallback;
  std::size_t used = 0;
  long long v = 0;
  try {
    v = std::stoll(it->second, &used);
  } catch (const std::exception&) {
    used = 0;
  }
  if (used == 0 || used != it->second.size() || v <= 0 || v > (1LL << 20))
    fail(file, "metadata '" + key + "' = \"" + it->second + "\", expected a positive integer (at most 2^20)");
  return v;
}
// A positive finite number from the safetensors metadata.
double meta_double(const std::map<std::string, std::string>& m, const std::string& key, double fallback,
                   const std::string& file) {
  auto it = m.find(key);
  if (it == m.end()) return fallback;
  std::size_t used = 0;
  double v = 0;
  try {
    v = std::stod(it->second, &used);
  } catch (const std::exception&) {
    used = 0;
  }
  if (used == 0 || used != it->second.size() || !std::isfinite(v) || v <= 0)
    fail(file, "metadata '" + key + "' = \"" + it->second + "\", expected a positive finite number");
  return v;
}
// A tensor dimension that later code divides by or sizes layers with: must be >= 1.
std::int64_t positive_dim(std::int64_t d, const std::string& key, std::size_t axis, const std::string& file) {
  if (d < 1) fail(file, "tensor '" + key + "' has " + std::to_string(d) + " along axis " + std::to_string(axis) + ", expected >= 1");
  return d;
}
// rows / per, where rows must be a positive multiple of per.
std::int64_t heads_of(std::int64_t rows, std::int64_t per, const std::string& key, const std::string& what,
                      const std::string& file) {
  if (rows < 1 || rows % per != 0)
    fail(file, "tensor '" + key + "' has " + std::to_string(rows) + " rows, expected a positive multiple of " + what +
                   " = " + std::to_string(per));
  return rows / per;
}

// The normaliser step of a processor file ("normalizer_processor" or "unnormalizer_processor").
void read_processor(const fs::path& dir, const std::string& name, const char* registry, Normalizer& norm) {
  const fs::path path = dir / name;
  if (!fs::exists(path)) return;  // processors are optional (identity normalisation)
  const json j = read_json(path);
  if (!j.contains("steps") || !j["steps"].is_array()) fail(path.string(), "missing array field 'steps'");
  for (const auto& step : j["steps"]) {
    if (!step.contains("registry_name") || step["registry_name"] != registry) continue;
    const json cfg = step.value("config", json::object());
    norm.eps = field_or<double>(cfg, "eps", 1e-8, path.string());
    std::map<std::string, std::string> type_of;
    if (cfg.contains("features"))
      for (auto it = cfg["features"].begin(); it != cfg["features"].end(); ++it)
        type_of[it.key()] = it.value().value("type", "");
    std::map<std::string, std::string> norm_map;
    if (cfg.contains("norm_map"))
      for (auto it = cfg["norm_map"].begin(); it != cfg["norm_map"].end(); ++it)
        norm_map[it.key()] = it.value().get<std::string>();
    if (!step.contains("state_file")) fail(path.string(), std::string("step '") + registry + "' names no 'state_file'");
    const fs::path state_path = dir / step["state_file"].get<std::string>();
    const auto st = io::read_safetensors(state_path.string());
    for (const auto& kv : type_of) {
      auto m = norm_map.find(kv.second);
      const NormMode mode =
          m == norm_map.end() ? NormMode::kIdentity : parse_norm_mode(m->second, path.string() + ": norm_map." + kv.second);
      FeatureStats& fsx = norm.features[kv.first];
      fsx.mode = mode;
      for (const auto& t : st.tensors)
        if (t.first.rfind(kv.first + ".", 0) == 0 && t.first.find('.', kv.first.size() + 1) == std::string::npos)
          fsx.stats[t.first.substr(kv.first.size() + 1)] = t.second.data;
    }
    auto p = norm.problems();
    if (!p.empty()) fail(state_path.string(), p[0]);
    return;
  }
}

}  // namespace


SmolVLAConfig read_smolvla_config(const std::string& dir) {
  const fs::path root(dir);
  const fs::path cfg_path = root / "config.json";
  const std::string cf = cfg_path.string();
  const json j = read_json(cfg_path);
  if (j.value("type", std::string()) != "smolvla")
    fail(cf, "field 'type' = " + (j.contains("type") ? j["type"].dump() : std::string("(missing)")) + ", expected \"smolvla\"");
  const fs::path st_path = root / "model.safetensors";
  const std::string sf = st_path.string();
  std::map<std::string, std::string> meta;
  std::map<std::string, io::StEntry> raw = io::read_safetensors_header(sf, &meta);
  std::map<std::string, io::StEntry> h;
  for (auto& kv : raw) h[canonical(kv.first)] = kv.second;

  SmolVLAConfig c;
  auto& v = c.prefix.vision;
  const std::string pe_key = kVlm + "vision_model.embeddings.patch_embedding.weight";
  const auto& pe = need(h, pe_key, 4, sf);
  v.width = positive_dim(pe.shape[0], pe_key, 0, sf);
  v.patch_size = positive_dim(pe.shape[2], pe_key, 2, sf);
  const auto& pos = need(h, kVlm + "vision_model.embeddings.position_embedding.weight", 2, sf);
  const auto side = static_cast<std::int64_t>(std::llround(std::sqrt(static_cast<double>(pos.shape[0]))));
  if (side * side != pos.shape[0]) fail(sf, "position_embedding rows (" + std::to_string(pos.shape[0]) + ") are not a square number of patches");
  v.image_size = side * v.patch_size;
  v.n_layers = count_layers(h, kVlm + "vision_model.encoder.layers.", "layer_norm1.weight");
  if (v.n_layers == 0) fail(sf, "no vision encoder layers (" + kVlm + "vision_model.encoder.layers.0.*)");
  v.mlp_dim = need(h, kVlm + "vision_model.encoder.layers.0.mlp.fc1.weight", 2, sf).shape[0];
  v.n_heads = meta_int(meta, "guard.vision.n_heads", std::max<std::int64_t>(1, v.width / 64), sf);
  if (v.width % v.n_heads != 0)
    fail(sf, "metadata 'guard.vision.n_heads' = " + std::to_string(v.n_heads) + " does not divide the vision width " +
                 std::to_string(v.width));
  v.layer_norm_eps = meta_double(meta, "guard.vision.layer_norm_eps", v.layer_norm_eps, sf);
  const auto& proj = need(h, kVlm + "connector.modality_projection.proj.weight", 2, sf);
  const auto s2 = proj.shape[1] / v.width;
  v.scale_factor = static_cast<std::int64_t>(std::llround(std::sqrt(static_cast<double>(s2))));
  if (v.scale_factor * v.scale_factor * v.width != proj.shape[1])
    fail(sf, "connector proj input " + std::to_string(proj.shape[1]) + " is not vision width x scale^2");

  auto& t = c.prefix.text;
  const auto& emb = need(h, kVlm + "text_model.embed_tokens.weight", 2, sf);
  t.vocab_size = positive_dim(emb.shape[0], kVlm + "text_model.embed_tokens.weight", 0, sf);
  t.width = positive_dim(emb.shape[1], kVlm + "text_model.embed_tokens.weight", 1, sf);
  t.head_dim = meta_int(meta, "guard.text.head_dim", 64, sf);
  t.n_layers = count_layers(h, kVlm + "text_model.layers.", "input_layernorm.weight");
  if (t.n_layers == 0) fail(sf, "no text layers (" + kVlm + "text_model.layers.0.*)");
  {
    const std::string q = kVlm + "text_model.layers.0.self_attn.q_proj.weight", k = kVlm + "text_model.layers.0.self_attn.k_proj.weight";
    t.n_heads = heads_of(need(h, q, 2, sf).shape[0], t.head_dim, q, "guard.text.head_dim", sf);
    t.n_kv_heads = heads_of(need(h, k, 2, sf).shape[0], t.head_dim, k, "guard.text.head_dim", sf);
    if (t.n_heads % t.n_kv_heads != 0)
      fail(sf, "text attention: " + std::to_string(t.n_heads) + " query heads are not a multiple of " +
                   std::to_string(t.n_kv_heads) + " key/value heads (" + q + ", " + k + ")");
  }
  t.mlp_dim = need(h, kVlm + "text_model.layers.0.mlp.gate_proj.weight", 2, sf).shape[0];
  t.rms_norm_eps = meta_double(meta, "guard.text.rms_norm_eps", t.rms_norm_eps, sf);
  const std::int64_t num_vlm_layers = field_or<std::int64_t>(j, "num_vlm_layers", t.n_layers, cf);
  if (num_vlm_layers <= 0 || num_vlm_layers > t.n_layers)
    fail(cf, "num_vlm_layers = " + std::to_string(num_vlm_layers) + " but model.safetensors has " +
                 std::to_string(t.n_layers) + " text layers");
  t.n_layers = num_vlm_layers;
  c.prefix.max_state_dim = need(h, "model.state_proj.weight", 2, sf).shape[1];

  auto& e = c.expert;
  const auto& ain = need(h, "model.action_in_proj.weight", 2, sf);
  e.width = positive_dim(ain.shape[0], "model.action_in_proj.weight", 0, sf);
  e.max_action_dim = positive_dim(ain.shape[1], "model.action_in_proj.weight", 1, sf);
  e.n_layers = count_layers(h, kExpert + "layers.", "input_layernorm.weight");
  if (e.n_layers == 0) fail(sf, "no action-expert layers (" + kExpert + "layers.0.*)");
  e.head_dim = t.head_dim;
  {
    const std::string q = kExpert + "layers.0.self_attn.q_proj.weight";
    e.n_heads = heads_of(need(h, q, 2, sf).shape[0], e.head_dim, q, "guard.text.head_dim", sf);
  }
  e.n_kv_heads = t.n_kv_heads;
  e.mlp_dim = need(h, kExpert + "layers.0.mlp.gate_proj.weight", 2, sf).shape[0];
  e.rms_norm_eps = t.rms_norm_eps;
  e.self_attn_every_n_layers = field_or<std::int64_t>(j, "self_attn_every_n_layers", 2, cf);
  e.chunk_size = field_or<std::int64_t>(j, "chunk_size", 50, cf);
  e.min_period = field_or<double>(j, "min_period", 4e-3, cf);
  e.max_period = field_or<double>(j, "max_period", 4.0, cf);
  if (field_or<std::int64_t>(j, "max_action_dim", e.max_action_dim, cf) != e.max_action_dim)
    fail(cf, "max_action_dim disagrees with model.action_in_proj.weight " + shape_str(ain.shape));
  if (field_or<std::int64_t>(j, "max_state_dim", c.prefix.max_state_dim, cf) != c.prefix.max_state_dim)
    fail(cf, "max_state_dim disagrees with model.state_proj.weight");
  c.num_steps = field_or<std::int64_t>(j, "num_steps", 10, cf);
  c.n_action_steps = field_or<std::int64_t>(j, "n_action_steps", e.chunk_size, cf);
  c.tokenizer_max_length = field_or<std::int64_t>(j, "tokenizer_max_length", 48, cf);

  // Features: cameras (VISUAL) in file order, the state and the action.
  c.camera_keys.clear();
  if (!j.contains("input_features") || !j["input_features"].is_object()) fail(cf, "missing object field 'input_features'");
  for (auto it = j["input_features"].begin(); it != j["input_features"].end(); ++it) {
    const std::string type = it.value().value("type", "");
    const auto shape = it.value().value("shape", std::vector<std::int64_t>{});
    if (type == "VISUAL") c.camera_keys.push_back(it.key());
    if (type == "STATE") {
      if (shape.size() != 1) fail(cf, "input_features." + it.key() + ".shape = " + shape_str(shape) + ", expected [state_dim]");
      c.state_key = it.key();
      c.state_dim = shape[0];
    }
  }
  c.prefix.n_cameras = static_cast<std::int64_t>(c.camera_keys.size());
  if (!j.contains("output_features") || !j["output_features"].is_object()) fail(cf, "missing object field 'output_features'");
  for (auto it = j["output_features"].begin(); it != j["output_features"].end(); ++it) {
    if (it.value().value("type", "") != "ACTION") continue;
    const auto shape = it.value().value("shape", std::vector<std::int64_t>{});
    if (shape.size() != 1) fail(cf, "output_features." + it.key() + ".shape = " + shape_str(shape) + ", expected [action_dim]");
    c.action_key = it.key();
    c.action_dim = shape[0];
  }
  if (j.contains("normalization_mapping")) {
    const auto& nm = j["normalization_mapping"];
    if (nm.contains("STATE")) c.state_norm = parse_norm_mode(nm["STATE"].get<std::string>(), cf + ": normalization_mapping.STATE");
    if (nm.contains("ACTION")) c.action_norm = parse_norm_mode(nm["ACTION"].get<std::string>(), cf + ": normalization_mapping.ACTION");
  }
  auto problems = c.problems();
  if (!problems.empty()) fail(dir, "inconsistent checkpoint: " + problems[0]);
  return c;
}

std::vector<std::string> load_parameters(SmolVLA& policy, const std::map<std::string, at::Tensor>& tensors) {
  std::map<std::string, const at::Tensor*> by_key;
  for (const auto& kv : tensors) by_key[canonical(kv.first)] = &kv.second;
  std::set<std::string> used;
  torch::NoGradGuard no_grad;
  for (auto& p : policy.named_parameters()) {
    auto it = by_key.find(p.first);
    if (it == by_key.end()) throw std::runtime_error("checkpoint: missing tensor '" + p.first + "' (expected shape " +
                                                     shape_str(p.second.sizes().vec()) + ")");
    const at::Tensor& src = *it->second;
    if (src.sizes() != p.second.sizes())
      throw std::runtime_error("checkpoint: tensor '" + p.first + "' has shape " + shape_str(src.sizes().vec()) +
                               ", expected " + shape_str(p.second.sizes().vec()));
    p.second.copy_(src);
    used.insert(p.first);
  }
  std::vector<std::string> unused;
  for (const auto& kv : by_key)
    if (!used.count(kv.first)) unused.push_back(kv.first);
  return unused;
}

std::unique_ptr<SmolVLA> load_smolvla(const std::string& dir, LoadReport* report) {
  const SmolVLAConfig config = read_smolvla_config(dir);
  auto policy = std::make_unique<SmolVLA>(config, 0);
  const std::string sf = (fs::path(dir) / "model.safetensors").string();
  const auto st = io::read_safetensors(sf);
  std::vector<std::string> unused;
  try {
    unused = load_parameters(*policy, to_tensors(st));
  } catch (const std::runtime_error& e) {
    fail(sf, e.what());
  }
  read_processor(dir, "policy_preprocessor.json", "normalizer_processor", policy->normalizer());
  Normalizer post;
  read_processor(dir, "policy_postprocessor.json", "unnormalizer_processor", post);
  for (auto& kv : post.features) policy->normalizer().features.emplace(kv.first, kv.second);  // pre wins on overlap
  if (report) {
    report->unused_keys = unused;
    report->n_tensors = static_cast<std::int64_t>(st.tensors.size());
    report->dtype_counts.clear();
    for (const auto& kv : st.tensors) ++report->dtype_counts[kv.second.dtype];
  }
  return policy;
}

namespace {

bool stored_bf16(const std::string& key, const ExpertConfig& e) {
  // LeRobot's smolvla_base: model.* heads and the expert's cross-attention k/v_proj are F32.
  if (key.rfind("model.vlm_with_expert.", 0) != 0) return false;
  if (key.rfind(kExpert + "layers.", 0) == 0) {
    const auto rest = key.substr((kExpert + "layers.").size());
    const auto layer = std::stoll(rest.substr(0, rest.find('.')));
    const bool kv = rest.find(".self_attn.k_proj.") != std::string::npos || rest.find(".self_attn.v_proj.") != std::string::npos;
    if (kv && !e.is_self_attn_layer(layer)) return false;
  }
  return true;
}

void write_json(const fs::path& path, const json& j) {
  std::ofstream f(path);
  if (!f) fail(path.string(), "cannot open for writing");
  f << j.dump(2) << "\n";
  if (!f) fail(path.string(), "write error");
}

json feature(const char* type, std::vector<std::int64_t> shape) { return {{"type", type}, {"shape", shape}}; }

}  // namespace

void save_smolvla(const SmolVLA& policy, const std::string& dir, const SaveOptions& options) {
  const fs::path root(dir);
  fs::create_directories(root);
  const SmolVLAConfig& c = policy.config();
  std::map<std::string, io::StTensor> tensors;
  for (const auto& p : policy.named_parameters())
    tensors[p.first] = from_tensor(p.second, options.lerobot_dtypes && stored_bf16(p.first, c.expert) ? "BF16" : "F32");
  std::map<std::string, std::string> meta{{"format", "pt"},
                                          {"guard.vision.n_heads", std::to_string(c.prefix.vision.n_heads)},
                                          {"guard.text.head_dim", std::to_string(c.prefix.text.head_dim)}};
  std::ostringstream eps;
  eps.precision(17);
  eps << c.prefix.text.rms_norm_eps;
  meta["guard.text.rms_norm_eps"] = eps.str();
  eps.str("");
  eps << c.prefix.vision.layer_norm_eps;
  meta["guard.vision.layer_norm_eps"] = eps.str();
  io::write_safetensors((root / "model.safetensors").string(), tensors, meta);

  json in = json::object();
  const auto S = c.prefix.vision.image_size;
  for (const auto& k : c.camera_keys) in[k] = feature("VISUAL", {3, S, S});
  in[c.state_key] = feature("STATE", {c.state_dim});
  json out = {{c.action_key, feature("ACTION", {c.action_dim})}};
  // The normaliser's own modes win over the config's (they are what the state files hold).
  auto mode_of = [&](const std::string& key, NormMode fallback) {
    auto it = policy.normalizer().features.find(key);
    return it == policy.normalizer().features.end() ? fallback : it->second.mode;
  };
  json nm = {{"VISUAL", "IDENTITY"},
             {"STATE", norm_mode_name(mode_of(c.state_key, c.state_norm))},
             {"ACTION", norm_mode_name(mode_of(c.action_key, c.action_norm))}};
  json cfg = {{"type", "smolvla"},
              {"n_obs_steps", 1},
              {"input_features", in},
              {"output_features", out},
              {"normalization_mapping", nm},
              {"chunk_size", c.expert.chunk_size},
              {"n_action_steps", c.n_action_steps},
              {"max_state_dim", c.prefix.max_state_dim},
              {"max_action_dim", c.expert.max_action_dim},
              {"resize_imgs_with_padding", {S, S}},
              {"tokenizer_max_length", c.tokenizer_max_length},
              {"num_steps", c.num_steps},
              {"num_vlm_layers", c.prefix.text.n_layers},
              {"num_expert_layers", c.expert.n_layers},
              {"self_attn_every_n_layers", c.expert.self_attn_every_n_layers},
              {"expert_width_multiplier", static_cast<double>(c.expert.width) / static_cast<double>(c.prefix.text.width)},
              {"attention_mode", "cross_attn"},
              {"min_period", c.expert.min_period},
              {"max_period", c.expert.max_period},
              {"add_image_special_tokens", false},
              {"pad_language_to", "max_length"}};
  write_json(root / "config.json", cfg);

  // Normaliser state files and the processor descriptions that name them.
  std::map<std::string, io::StTensor> stats;
  for (const auto& kv : policy.normalizer().flat()) stats[kv.first] = {"F32", {static_cast<std::int64_t>(kv.second.size())}, kv.second};
  json features = json::object();
  for (const auto& k : c.camera_keys) features[k] = feature("VISUAL", {3, S, S});
  features[c.state_key] = feature("STATE", {c.state_dim});
  features[c.action_key] = feature("ACTION", {c.action_dim});
  const std::string pre_state = "policy_preprocessor_step_0_normalizer_processor.safetensors";
  const std::string post_state = "policy_postprocessor_step_0_unnormalizer_processor.safetensors";
  io::write_safetensors((root / pre_state).string(), stats);
  io::write_safetensors((root / post_state).string(), stats);
  json norm_cfg = {{"eps", policy.normalizer().eps}, {"features", features}, {"norm_map", nm}};
  write_json(root / "policy_preprocessor.json",
             {{"name", "policy_preprocessor"},
              {"steps",
               {{{"registry_name", "normalizer_processor"}, {"config", norm_cfg}, {"state_file", pre_state}}}}});
  write_json(root / "policy_postprocessor.json",
             {{"name", "policy_postprocessor"},
              {"steps",
               {{{"registry_name", "unnormalizer_processor"}, {"config", norm_cfg}, {"state_file", post_state}}}}});
}

}  // namespace smolvla
}  // namespace guard
