// The torch-free half of the checkpoint-folder reader (checkpoint_config.h):
// config.json plus the model.safetensors header and metadata, and the
// normaliser statistics of the processor files. No libtorch here: the fuzz
// build (fuzz/CMakeLists.txt) compiles this file on its own. The weights
// (load_parameters, load_smolvla, save_smolvla) stay in checkpoint.cpp.
#include "guard/policies/smolvla/checkpoint_config.h"

#include <nlohmann/json.hpp>

#include <algorithm>
#include <cmath>
#include <filesystem>
#include <map>
#include <stdexcept>
#include <string>
#include <utility>
#include <vector>

#include "guard/io/safetensors.h"
#include "policies/smolvla/checkpoint_keys.h"
#include "policies/smolvla/json_fields.h"

namespace guard {
namespace smolvla {

namespace fs = std::filesystem;
using json = nlohmann::json;
using json_fields::Field;
using checkpoint_keys::canonical;
using checkpoint_keys::kExpert;
using checkpoint_keys::kVlm;
using checkpoint_keys::shape_str;

namespace {

[[noreturn]] void fail(const std::string& file, const std::string& msg) { throw std::runtime_error(file + ": " + msg); }

// parse_norm_mode for a mode name read from a file: its std::invalid_argument
// (the message already names the file and field) becomes the std::runtime_error
// that the readers document.
NormMode norm_mode(const std::string& name, const std::string& where) {
  try {
    return parse_norm_mode(name, where);
  } catch (const std::invalid_argument& e) {
    throw std::runtime_error(e.what());
  }
}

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
// A tensor dimension that later code divides by or sizes layers with: must be
// >= 1, and at most kMaxConfigSize like every size of config.json (a header can
// declare [2^40, 0] in a few bytes; the model built from it would not fit).
std::int64_t positive_dim(std::int64_t d, const std::string& key, std::size_t axis, const std::string& file) {
  if (d < 1) fail(file, "tensor '" + key + "' has " + std::to_string(d) + " along axis " + std::to_string(axis) + ", expected >= 1");
  if (d > kMaxConfigSize)
    fail(file, "tensor '" + key + "' has " + std::to_string(d) + " along axis " + std::to_string(axis) +
                   ", expected at most 2^20 = " + std::to_string(kMaxConfigSize));
  return d;
}
// rows / per, where rows must be a positive multiple of per.
std::int64_t heads_of(std::int64_t rows, std::int64_t per, const std::string& key, const std::string& what,
                      const std::string& file) {
  if (rows > kMaxConfigSize)
    fail(file, "tensor '" + key + "' has " + std::to_string(rows) + " rows, expected at most 2^20 = " +
                   std::to_string(kMaxConfigSize));
  if (rows < 1 || rows % per != 0)
    fail(file, "tensor '" + key + "' has " + std::to_string(rows) + " rows, expected a positive multiple of " + what +
                   " = " + std::to_string(per));
  return rows / per;
}

// The normaliser step of a processor file ("normalizer_processor" or
// "unnormalizer_processor"); false when the file does not exist (whether the
// policy may go without it is check_declared_normalization's call).
bool read_processor(const fs::path& dir, const std::string& name, const char* registry, NormalizerStats& norm) {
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
      const NormMode mode = m == norm_map.end() ? NormMode::kIdentity : norm_mode(m->second.first, m->second.second);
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

// A feature that config.json's normalization_mapping declares normalised
// (MEAN_STD, MIN_MAX, QUANTILES) must have that mode and its statistics in the
// processor files: a folder whose normaliser files are missing or incomplete
// would otherwise run unnormalised without a word. A config without a
// normalization_mapping, or one that says IDENTITY, needs no statistics.
void check_declared_normalization(const std::string& dir, const SmolVLAConfig& c, const NormalizerStats& norm, bool has_pre,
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

// `keys` (members of the object `member` of the JSON text) in the order the
// text lists them: an order-keeping parse (nlohmann::ordered_json) of text that
// already parsed as JSON. A key listed twice keeps its first place.
std::vector<std::string> file_order(const std::string& text, const char* member, const std::vector<std::string>& keys) {
  const auto oj = nlohmann::ordered_json::parse(text);
  std::vector<std::string> out;
  auto it = oj.find(member);
  if (it == oj.end() || !it->is_object()) return keys;
  for (auto f = it->begin(); f != it->end(); ++f)
    if (std::find(keys.begin(), keys.end(), f.key()) != keys.end() &&
        std::find(out.begin(), out.end(), f.key()) == out.end())
      out.push_back(f.key());
  return out.size() == keys.size() ? out : keys;
}

// LeRobot SmolVLA settings that change what the policy computes but that this
// implementation does not implement: refused by name (file, field, expected
// value) instead of being ignored. Absent or null fields take LeRobot's
// defaults, which are the implemented ones.
void refuse_unsupported(const Field& cfg, std::int64_t image_size) {
  auto must_be_false = [&](const char* key, const char* why) {
    if (cfg.has(key) && cfg.at(key).boolean()) cfg.at(key).fail(std::string("false (") + why + ")");
  };
  must_be_false("add_image_special_tokens", "GUARD's SmolVLA puts no special tokens around the image features");
  must_be_false("adapt_to_pi_aloha", "the Aloha joint/gripper space conversion is not implemented");
  must_be_false("use_delta_joint_actions_aloha", "delta joint actions are not implemented");
  if (cfg.has("resize_imgs_with_padding")) {
    const Field r = cfg.at("resize_imgs_with_padding");
    const auto hw = r.int_array();
    if (hw.size() != 2 || hw[0] != image_size || hw[1] != image_size)
      r.fail("[" + std::to_string(image_size) + ", " + std::to_string(image_size) +
             "] (the vision tower's input side, from model.safetensors' position_embedding)");
  }
  if (cfg.has("vlm_model_name") && cfg.at("vlm_model_name").str() != kSmolVlmName)
    cfg.at("vlm_model_name").fail(std::string("\"") + kSmolVlmName + "\" (the VLM this implementation follows)");
  if (cfg.has("empty_cameras") && cfg.at("empty_cameras").int64() != 0)
    cfg.at("empty_cameras").fail("0 (cameras are the VISUAL input_features; empty cameras are not added)");
  if (cfg.has("attention_mode") && cfg.at("attention_mode").str() != "cross_attn")
    cfg.at("attention_mode").fail("\"cross_attn\" (the only attention mode implemented)");
  if (cfg.has("pad_language_to")) {
    const std::string p = cfg.at("pad_language_to").str();
    if (p != "max_length" && p != "longest") cfg.at("pad_language_to").fail("\"max_length\" or \"longest\"");
  }
}

}  // namespace

SmolVLAConfig read_smolvla_config(const std::string& dir) {
  const fs::path root(dir);
  const fs::path cfg_path = root / "config.json";
  const std::string cf = cfg_path.string();
  const std::string cfg_text = json_fields::read_text_file(cf);
  const json j = json_fields::parse_json(cfg_text, cf);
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
  const std::string pos_key = kVlm + "vision_model.embeddings.position_embedding.weight";
  const auto& pos = need(h, pos_key, 2, sf);
  // Patches per image: a square of at most 2^20 x 2^20 (checked before squaring the root).
  if (pos.shape[0] < 1 || pos.shape[0] > kMaxConfigSize * kMaxConfigSize)
    fail(sf, "tensor '" + pos_key + "' has " + std::to_string(pos.shape[0]) +
                 " rows, expected a square number of patches in [1, 2^40]");
  const auto side = static_cast<std::int64_t>(std::llround(std::sqrt(static_cast<double>(pos.shape[0]))));
  if (side * side != pos.shape[0]) fail(sf, "position_embedding rows (" + std::to_string(pos.shape[0]) + ") are not a square number of patches");
  v.image_size = side * v.patch_size;  // both <= 2^20: no overflow
  if (v.image_size > kMaxConfigSize)
    fail(sf, "tensor '" + pos_key + "' gives an image side of " + std::to_string(side) + " patches x patch size " +
                 std::to_string(v.patch_size) + " = " + std::to_string(v.image_size) + " pixels, expected at most 2^20");
  v.n_layers = count_layers(h, kVlm + "vision_model.encoder.layers.", "layer_norm1.weight");
  if (v.n_layers == 0) fail(sf, "no vision encoder layers (" + kVlm + "vision_model.encoder.layers.0.*)");
  {
    const std::string fc1 = kVlm + "vision_model.encoder.layers.0.mlp.fc1.weight";
    v.mlp_dim = positive_dim(need(h, fc1, 2, sf).shape[0], fc1, 0, sf);
  }
  v.n_heads = meta_int(meta, "guard.vision.n_heads", std::max<std::int64_t>(1, v.width / 64), sf);
  if (v.width % v.n_heads != 0)
    fail(sf, "metadata 'guard.vision.n_heads' = " + std::to_string(v.n_heads) + " does not divide the vision width " +
                 std::to_string(v.width));
  v.layer_norm_eps = meta_double(meta, "guard.vision.layer_norm_eps", v.layer_norm_eps, sf);
  const std::string proj_key = kVlm + "connector.modality_projection.proj.weight";
  const auto& proj = need(h, proj_key, 2, sf);
  positive_dim(proj.shape[1], proj_key, 1, sf);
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
  {
    const std::string gate = kVlm + "text_model.layers.0.mlp.gate_proj.weight";
    t.mlp_dim = positive_dim(need(h, gate, 2, sf).shape[0], gate, 0, sf);
  }
  t.rms_norm_eps = meta_double(meta, "guard.text.rms_norm_eps", t.rms_norm_eps, sf);
  const std::int64_t num_vlm_layers = cfg.int64_or("num_vlm_layers", t.n_layers);
  if (num_vlm_layers <= 0 || num_vlm_layers > t.n_layers)
    fail(cf, "num_vlm_layers = " + std::to_string(num_vlm_layers) + " but model.safetensors has " +
                 std::to_string(t.n_layers) + " text layers");
  t.n_layers = num_vlm_layers;
  c.prefix.max_state_dim = positive_dim(need(h, "model.state_proj.weight", 2, sf).shape[1], "model.state_proj.weight", 1, sf);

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
  {
    const std::string gate = kExpert + "layers.0.mlp.gate_proj.weight";
    e.mlp_dim = positive_dim(need(h, gate, 2, sf).shape[0], gate, 0, sf);
  }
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
  // nlohmann::json sorts object keys; LeRobot keeps the file's order of the
  // VISUAL features, and camera block c of the prefix is the c-th of them.
  c.camera_keys = file_order(cfg_text, "input_features", c.camera_keys);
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
    if (nm.has("STATE")) c.state_norm = norm_mode(nm.at("STATE").str(), nm.at("STATE").where());
    if (nm.has("ACTION")) c.action_norm = norm_mode(nm.at("ACTION").str(), nm.at("ACTION").where());
  }
  refuse_unsupported(cfg, v.image_size);
  auto problems = c.problems();
  if (!problems.empty()) fail(dir, "inconsistent checkpoint: " + problems[0]);
  return c;
}

NormalizerStats read_normalizer_stats(const std::string& dir, const SmolVLAConfig& config) {
  NormalizerStats stats;
  const bool has_pre = read_processor(dir, "policy_preprocessor.json", "normalizer_processor", stats);
  NormalizerStats post;
  const bool has_post = read_processor(dir, "policy_postprocessor.json", "unnormalizer_processor", post);
  for (auto& kv : post.features) stats.features.emplace(kv.first, kv.second);  // pre wins on overlap
  check_declared_normalization(dir, config, stats, has_pre, has_post);
  return stats;
}

std::string find_tokenizer_file(const std::string& dir) {
  const fs::path root(dir);
  std::error_code ec;
  auto is_file = [&](const fs::path& p) { return fs::exists(fs::symlink_status(p, ec)); };
  // What the preprocessor's tokenizer step names (a folder inside DIR, or a hub repo).
  std::string named, named_where;
  const fs::path pre = root / "policy_preprocessor.json";
  if (is_file(pre)) {
    const json j = read_json(pre);
    const Field top(j, pre.string());
    for (const auto& step : top.at("steps", "an array of processor steps").require_array().elements()) {
      step.require_object();
      if (step.str_or("registry_name", "") != "tokenizer_processor" || !step.has("config")) continue;
      const Field cfg = step.at("config").require_object();
      if (cfg.has("tokenizer_name")) {
        named = cfg.at("tokenizer_name").str();
        named_where = cfg.at("tokenizer_name").where();
      }
      break;
    }
  }
  // A hub repo id is "owner/name"; anything else names a local folder (relative: inside DIR).
  const fs::path rel(named);
  const bool hub = !named.empty() && rel.is_relative() && std::count(named.begin(), named.end(), '/') == 1 &&
                   named.front() != '.' && !fs::is_directory(root / rel, ec);
  const bool local = !named.empty() && !hub;
  const fs::path folder = rel.is_absolute() ? rel : root / rel;
  std::vector<fs::path> candidates;
  if (local) candidates.push_back(folder / "tokenizer.json");
  candidates.push_back(root / "tokenizer.json");
  candidates.push_back(root / "tokenizer" / "tokenizer.json");
  for (const auto& c : candidates)
    if (is_file(c)) return c.string();
  std::string msg = dir + ": no tokenizer: expected " + (root / "tokenizer" / "tokenizer.json").string() +
                    " (newer LeRobot saves it there, tokenizer_name \"tokenizer\") or " +
                    (root / "tokenizer.json").string();
  if (local) {
    msg += "; " + named_where + " = \"" + named + "\" names the folder " + folder.string() +
           (fs::is_directory(folder, ec) ? ", which holds no tokenizer.json" : ", which does not exist");
  } else {
    std::string repo = named, where = named_where;
    if (repo.empty()) {  // no tokenizer step: the VLM of config.json (LeRobot's default when absent)
      repo = kSmolVlmName;
      where = (root / "config.json").string() + ": vlm_model_name";
      try {
        const json cj = read_json(root / "config.json");
        if (cj.is_object() && cj.contains("vlm_model_name") && cj["vlm_model_name"].is_string())
          repo = cj["vlm_model_name"].get<std::string>();
        else
          where += " (default)";
      } catch (const std::runtime_error&) {
        where += " (default)";
      }
    }
    msg += "; " + where + " = \"" + repo + "\" is a Hugging Face repo this folder does not ship (copy that repo's " +
           "tokenizer.json into " + (root / "tokenizer").string() + "/)";
  }
  throw std::runtime_error(msg);
}

}  // namespace smolvla
}  // namespace guard
