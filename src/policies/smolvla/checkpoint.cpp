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
#include "policies/smolvla/json_fields.h"

namespace guard {
namespace smolvla {

namespace fs = std::filesystem;
using json = nlohmann::json;
using json_fields::Field;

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

// A regular file's JSON (a FIFO or a directory is refused before open()).
json read_json(const fs::path& path) {
  return json_fields::parse_json(json_fields::read_text_file(path.string()), path.string());
}

// Sizes in config.json: positive and bounded (they size tensors and loops).
constexpr std::int64_t kMaxConfigSize = 1 << 20;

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

// The normaliser step of a processor file ("normalizer_processor" or
// "unnormalizer_processor"); false when the file does not exist (whether the
// policy may go without it is check_declared_normalization's call).
bool read_processor(const fs::path& dir, const std::string& name, const char* registry, Normalizer& norm) {
  const fs::path path = dir / name;
  std::error_code ec;
  if (!fs::exists(fs::symlink_status(path, ec))) return false;
  const json j = read_json(path);
  const Field root(j, path.string());
  const Field steps = root.at("steps", "an array of processor steps").require_array();
  for (const auto& step : steps.elements()) {
    step.require_object();
    if (step.str_or("registry_name", "") != registry) continue;
    const json empty = json::object();
    const Field cfg = step.has("config") ? step.at("config").require_object() : Field(empty, path.string(), step.path() + ".config");
    norm.eps = cfg.number_or("eps", 1e-8);
    if (norm.eps < 0) cfg.at("eps").fail("a finite number >= 0");
    std::map<std::string, std::string> type_of;
    if (cfg.has("features"))
      for (const auto& f : cfg.at("features").items()) type_of[f.first] = f.second.require_object().str_or("type", "");
    std::map<std::string, std::pair<std::string, std::string>> norm_map;  // type -> (mode, where)
    if (cfg.has("norm_map"))
      for (const auto& m : cfg.at("norm_map").items()) norm_map[m.first] = {m.second.str(), m.second.where()};
    const fs::path state_path = dir / step.at("state_file", "the name of the statistics file").str();
    const io::Safetensors st = io::read_safetensors(state_path.string());
    for (const auto& kv : type_of) {
      auto m = norm_map.find(kv.second);
      const NormMode mode = m == norm_map.end() ? NormMode::kIdentity : parse_norm_mode(m->second.first, m->second.second);
      FeatureStats& fsx = norm.features[kv.first];
      fsx.mode = mode;
      for (const auto& t : st.tensors)
        if (t.first.rfind(kv.first + ".", 0) == 0 && t.first.find('.', kv.first.size() + 1) == std::string::npos)
          fsx.stats[t.first.substr(kv.first.size() + 1)] = t.second.data;
    }
    auto p = norm.problems();
    if (!p.empty()) fail(state_path.string(), p[0]);
    return true;
  }
  return true;
}

// Every floating-point tensor of a weights file is finite (a NaN or Inf weight
// would load and then make every action non-finite).
void check_finite_weights(const io::Safetensors& st, const std::string& file) {
  for (const auto& kv : st.tensors) {
    const std::string& d = kv.second.dtype;
    if (d != "F32" && d != "F16" && d != "BF16" && d != "F64") continue;
    std::int64_t bad = 0;
    for (float x : kv.second.data) bad += std::isfinite(x) ? 0 : 1;
    if (bad > 0)
      fail(file, "tensor '" + kv.first + "': " + std::to_string(bad) + " non-finite value" + (bad == 1 ? "" : "s") +
                     " (NaN/Inf) of " + std::to_string(kv.second.data.size()) + "; expected finite weights");
  }
}

// A feature that config.json's normalization_mapping declares normalised
// (MEAN_STD, MIN_MAX, QUANTILES) must have that mode and its statistics in the
// processor files: a folder whose normaliser files are missing or incomplete
// would otherwise run unnormalised without a word. A config without a
// normalization_mapping, or one that says IDENTITY, needs no statistics.
void check_declared_normalization(const std::string& dir, const SmolVLAConfig& c, const Normalizer& norm, bool has_pre,
                                  bool has_post) {
  const fs::path root(dir);
  const std::string cf = (root / "config.json").string();
  const json j = read_json(root / "config.json");
  const bool mapped = j.contains("normalization_mapping") && j["normalization_mapping"].is_object();
  auto check = [&](const char* type, const std::string& key, NormMode declared, std::int64_t dim) {
    auto it = norm.features.find(key);
    const bool normalised = it != norm.features.end() && it->second.mode != NormMode::kIdentity;
    if (mapped && j["normalization_mapping"].contains(type) && declared != NormMode::kIdentity) {
      const std::string what =
          cf + ": normalization_mapping." + type + " = " + norm_mode_name(declared) + " for '" + key + "'";
      if (!has_pre && !has_post)
        throw std::runtime_error(what + ", but " + (root / "policy_preprocessor.json").string() + " and " +
                                 "policy_postprocessor.json are missing (they name its statistics)");
      if (!normalised)
        throw std::runtime_error(what + ", but the processor files give it no " + norm_mode_name(declared) +
                                 " statistics (expected a normalizer step listing it, with its state file)");
      if (it->second.mode != declared)
        throw std::runtime_error(what + ", but the processor files normalise it with " + norm_mode_name(it->second.mode));
    }
    if (!normalised) return;
    for (const auto& s : it->second.stats)
      if (static_cast<std::int64_t>(s.second.size()) != dim && (s.first == "mean" || s.first == "std" || s.first == "min" ||
                                                               s.first == "max" || s.first == "q01" || s.first == "q99"))
        throw std::runtime_error(dir + ": normaliser statistic '" + key + "." + s.first + "' has " +
                                 std::to_string(s.second.size()) + " values, expected " + std::to_string(dim) +
                                 " (the " + type + " dimension in config.json)");
  };
  check("STATE", c.state_key, c.state_norm, c.state_dim);
  check("ACTION", c.action_key, c.action_norm, c.action_dim);
}

}  // namespace

SmolVLAConfig read_smolvla_config(const std::string& dir) {
  const fs::path root(dir);
  const fs::path cfg_path = root / "config.json";
  const std::string cf = cfg_path.string();
  const json j = read_json(cfg_path);
  const Field cfg(j, cf);
  cfg.require_object();
  if (!(j.contains("type") && j["type"].is_string() && j["type"].get<std::string>() == "smolvla"))
    fail(cf, "field 'type' = " + (j.contains("type") ? json_fields::describe(j["type"]) : std::string("(missing)")) + ", expected \"smolvla\"");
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
  const std::int64_t num_vlm_layers = cfg.int64_or("num_vlm_layers", t.n_layers);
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
  e.self_attn_every_n_layers = cfg.int64_or("self_attn_every_n_layers", 2, 0, kMaxConfigSize);
  e.chunk_size = cfg.int64_or("chunk_size", 50, 1, kMaxConfigSize);
  e.min_period = cfg.number_or("min_period", 4e-3);
  e.max_period = cfg.number_or("max_period", 4.0);
  if (cfg.int64_or("max_action_dim", e.max_action_dim) != e.max_action_dim)
    fail(cf, "max_action_dim disagrees with model.action_in_proj.weight " + shape_str(ain.shape));
  if (cfg.int64_or("max_state_dim", c.prefix.max_state_dim) != c.prefix.max_state_dim)
    fail(cf, "max_state_dim disagrees with model.state_proj.weight");
  c.num_steps = cfg.int64_or("num_steps", 10, 1, kMaxConfigSize);
  c.n_action_steps = cfg.int64_or("n_action_steps", e.chunk_size, 1, kMaxConfigSize);
  c.tokenizer_max_length = cfg.int64_or("tokenizer_max_length", 48, 1, kMaxConfigSize);

  // Features: cameras (VISUAL) in key order, the state and the action.
  c.camera_keys.clear();
  for (const auto& f : cfg.at("input_features", "an object of features").items()) {
    f.second.require_object();
    const std::string type = f.second.str_or("type", "");
    const auto shape = f.second.has("shape") ? f.second.at("shape").int_array(1, kMaxConfigSize) : std::vector<std::int64_t>{};
    if (type == "VISUAL") c.camera_keys.push_back(f.first);
    if (type == "STATE") {
      if (shape.size() != 1) fail(cf, "input_features." + f.first + ".shape = " + shape_str(shape) + ", expected [state_dim]");
      c.state_key = f.first;
      c.state_dim = shape[0];
    }
  }
  c.prefix.n_cameras = static_cast<std::int64_t>(c.camera_keys.size());
  for (const auto& f : cfg.at("output_features", "an object of features").items()) {
    f.second.require_object();
    if (f.second.str_or("type", "") != "ACTION") continue;
    const auto shape = f.second.has("shape") ? f.second.at("shape").int_array(1, kMaxConfigSize) : std::vector<std::int64_t>{};
    if (shape.size() != 1) fail(cf, "output_features." + f.first + ".shape = " + shape_str(shape) + ", expected [action_dim]");
    c.action_key = f.first;
    c.action_dim = shape[0];
  }
  if (cfg.has("normalization_mapping")) {
    const Field nm = cfg.at("normalization_mapping").require_object();
    for (const auto& m : nm.items()) m.second.str();  // every entry a mode name
    if (nm.has("STATE")) c.state_norm = parse_norm_mode(nm.at("STATE").str(), nm.at("STATE").where());
    if (nm.has("ACTION")) c.action_norm = parse_norm_mode(nm.at("ACTION").str(), nm.at("ACTION").where());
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
  check_finite_weights(st, sf);
  std::vector<std::string> unused;
  try {
    unused = load_parameters(*policy, to_tensors(st));
  } catch (const std::runtime_error& e) {
    fail(sf, e.what());
  }
  const bool has_pre = read_processor(dir, "policy_preprocessor.json", "normalizer_processor", policy->normalizer());
  Normalizer post;
  const bool has_post = read_processor(dir, "policy_postprocessor.json", "unnormalizer_processor", post);
  for (auto& kv : post.features) policy->normalizer().features.emplace(kv.first, kv.second);  // pre wins on overlap
  check_declared_normalization(dir, config, policy->normalizer(), has_pre, has_post);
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
  // A feature the normaliser does not hold is not normalised: IDENTITY (not the
  // config's default), so that the folder loads back as it ran.
  auto mode_of = [&](const std::string& key) {
    auto it = policy.normalizer().features.find(key);
    return it == policy.normalizer().features.end() ? NormMode::kIdentity : it->second.mode;
  };
  json nm = {{"VISUAL", "IDENTITY"},
             {"STATE", norm_mode_name(mode_of(c.state_key))},
             {"ACTION", norm_mode_name(mode_of(c.action_key))}};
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
