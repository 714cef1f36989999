#include "guard/policies/pi0/checkpoint.h"

#include <nlohmann/json.hpp>
#include <torch/torch.h>

#include <cmath>
#include <filesystem>
#include <fstream>
#include <random>
#include <set>
#include <sstream>
#include <stdexcept>

#include "guard/io/safetensors.h"
#include "guard/policies/smolvla/checkpoint_config.h"
#include "guard/policies/tensor_io.h"
#include "policies/pi0/keys.h"

namespace guard {
namespace pi0 {

namespace fs = std::filesystem;
using ojson = nlohmann::ordered_json;

namespace {

[[noreturn]] void fail(const std::string& where, const std::string& msg) { throw std::runtime_error(where + ": " + msg); }

std::string shape_str(const std::vector<std::int64_t>& s) {
  std::ostringstream os;
  os << "[";
  for (std::size_t i = 0; i < s.size(); ++i) os << (i ? ", " : "") << s[i];
  os << "]";
  return os.str();
}

bool starts_with(const std::string& s, const std::string& p) { return s.rfind(p, 0) == 0; }

ojson read_json(const fs::path& p) {
  std::ifstream f(p);
  if (!f) fail(p.string(), "cannot open");
  try {
    return ojson::parse(f);
  } catch (const std::exception& e) {
    fail(p.string(), std::string("not valid JSON (") + e.what() + ")");
  }
}

// The shape of a canonical key in the header, or fails naming it.
struct Header {
  std::string file;
  std::map<std::string, io::StEntry> entries;  // canonical keys
  std::map<std::string, std::string> meta;

  bool has(const std::string& k) const { return entries.count(k) != 0; }
  const std::vector<std::int64_t>& shape(const std::string& k, std::size_t rank) const {
    auto it = entries.find(k);
    if (it == entries.end()) fail(file, "missing tensor '" + k + "'");
    if (it->second.shape.size() != rank)
      fail(file, "tensor '" + k + "' has shape " + shape_str(it->second.shape) + ", expected rank " + std::to_string(rank));
    return it->second.shape;
  }
  // Number of layers: 1 + the largest i of "<prefix><i>." keys (0 when none).
  std::int64_t count_layers(const std::string& prefix) const {
    std::int64_t n = 0;
    for (auto it = entries.lower_bound(prefix); it != entries.end() && starts_with(it->first, prefix); ++it) {
      const std::string rest = it->first.substr(prefix.size());
      const auto dot = rest.find('.');
      try {
        n = std::max<std::int64_t>(n, std::stoll(rest.substr(0, dot)) + 1);
      } catch (const std::exception&) {
        fail(file, "tensor '" + it->first + "': expected a layer index after '" + prefix + "'");
      }
    }
    return n;
  }
  double meta_double(const std::string& k, double def) const {
    auto it = meta.find(k);
    if (it == meta.end()) return def;
    try {
      return std::stod(it->second);
    } catch (const std::exception&) {
      fail(file, "metadata '" + k + "' = '" + it->second + "', expected a number");
    }
  }
  std::int64_t meta_int(const std::string& k, std::int64_t def) const {
    auto it = meta.find(k);
    if (it == meta.end()) return def;
    try {
      return std::stoll(it->second);
    } catch (const std::exception&) {
      fail(file, "metadata '" + k + "' = '" + it->second + "', expected an integer");
    }
  }
};

std::int64_t json_int(const ojson& j, const std::string& file, const char* key, std::int64_t def) {
  if (!j.contains(key) || j[key].is_null()) return def;
  if (!j[key].is_number_integer()) fail(file, std::string("field '") + key + "': expected an integer, got " + j[key].dump());
  const auto v = j[key].get<std::int64_t>();
  if (v <= 0 || v > (1 << 24)) fail(file, std::string("field '") + key + "' = " + std::to_string(v) + ", expected 1..2^24");
  return v;
}

double json_double(const ojson& j, const std::string& file, const char* key, double def) {
  if (!j.contains(key) || j[key].is_null()) return def;
  if (!j[key].is_number()) fail(file, std::string("field '") + key + "': expected a number, got " + j[key].dump());
  return j[key].get<double>();
}

// The gemma stack dimensions under prefix P ("...language_model." or "...gemma_expert.model.").
GemmaConfig read_gemma(const Header& h, const std::string& P, const std::string& what, std::int64_t head_dim, double eps) {
  GemmaConfig g;
  g.n_layers = h.count_layers(P + "layers.");
  if (g.n_layers == 0) fail(h.file, "no " + what + " layers: expected tensors '" + P + "layers.<i>.*'");
  const auto& q = h.shape(P + "layers.0.self_attn.q_proj.weight", 2);
  const auto& k = h.shape(P + "layers.0.self_attn.k_proj.weight", 2);
  const auto& m = h.shape(P + "layers.0.mlp.gate_proj.weight", 2);
  g.width = q[1];
  g.head_dim = head_dim;
  if (q[0] % head_dim != 0 || k[0] % head_dim != 0)
    fail(h.file, "tensor '" + P + "layers.0.self_attn.q_proj.weight' has shape " + shape_str(q) + " and k_proj " +
                     shape_str(k) + ": rows are not a multiple of the head dim " + std::to_string(head_dim));
  g.n_heads = q[0] / head_dim;
  g.n_kv_heads = k[0] / head_dim;
  g.mlp_dim = m[0];
  g.rms_norm_eps = eps;
  return g;
}

}  // namespace

std::string canonical_key(const std::string& key) {
  std::string k = starts_with(key, "model.") ? key : "model." + key;
  if (starts_with(k, "model.time_mlp_in.")) k = "model.action_time_mlp_in." + k.substr(std::string("model.time_mlp_in.").size());
  if (starts_with(k, "model.time_mlp_out.")) k = "model.action_time_mlp_out." + k.substr(std::string("model.time_mlp_out.").size());
  return k;
}

Pi0Config read_pi0_config(const std::string& dir) {
  const fs::path root(dir);
  const std::string cf = (root / "config.json").string();
  const ojson j = read_json(root / "config.json");
  if (!j.is_object()) fail(cf, "expected a JSON object");
  if (!j.contains("type") || !j["type"].is_string()) fail(cf, "field 'type': missing, expected \"pi0\"");
  if (j["type"].get<std::string>() != "pi0") fail(cf, "field 'type' = " + j["type"].dump() + ", expected \"pi0\"");

  Header h;
  h.file = (root / "model.safetensors").string();
  for (auto& kv : io::read_safetensors_header(h.file, &h.meta)) {
    const std::string c = canonical_key(kv.first);
    if (h.entries.count(c)) fail(h.file, "tensors '" + kv.first + "' and another key both map to '" + c + "'");
    h.entries[c] = kv.second;
  }

  Pi0Config c;
  // vision
  const std::string V = keys::kVision;
  const auto& pw = h.shape(V + "embeddings.patch_embedding.weight", 4);
  const auto& pe = h.shape(V + "embeddings.position_embedding.weight", 2);
  c.vision.width = pw[0];
  c.vision.patch_size = pw[2];
  if (pw[1] != 3 || pw[2] != pw[3])
    fail(h.file, "tensor '" + V + "embeddings.patch_embedding.weight' has shape " + shape_str(pw) + ", expected [Dv, 3, p, p]");
  const auto side = static_cast<std::int64_t>(std::llround(std::sqrt(static_cast<double>(pe[0]))));
  if (side * side != pe[0] || pe[1] != c.vision.width)
    fail(h.file, "tensor '" + V + "embeddings.position_embedding.weight' has shape " + shape_str(pe) +
                     ", expected [a square number of patches, " + std::to_string(c.vision.width) + "]");
  c.vision.image_size = side * c.vision.patch_size;
  c.vision.n_layers = h.count_layers(V + "encoder.layers.");
  c.vision.mlp_dim = h.shape(V + "encoder.layers.0.mlp.fc1.weight", 2)[0];
  c.vision.n_heads = h.meta_int("guard.vision.n_heads", 16);
  c.vision.layer_norm_eps = h.meta_double("guard.vision.layer_norm_eps", 1e-6);
  // text and expert
  const std::int64_t head_dim = h.meta_int("guard.text.head_dim", 256);
  const double eps = h.meta_double("guard.rms_norm_eps", 1e-6);
  c.text = read_gemma(h, keys::kText, "language-model", head_dim, eps);
  c.expert = read_gemma(h, keys::kExpert, "action-expert", h.meta_int("guard.expert.head_dim", head_dim), eps);
  const std::string emb = h.has(keys::kEmbedTokens) ? keys::kEmbedTokens : keys::kLmHead;
  if (!h.has(emb))
    fail(h.file, "missing tensor '" + keys::kEmbedTokens + "' (and no tied '" + keys::kLmHead + "' to use instead)");
  c.vocab_size = h.shape(emb, 2)[0];
  c.max_state_dim = h.shape("model.state_proj.weight", 2)[1];
  c.max_action_dim = h.shape("model.action_in_proj.weight", 2)[1];

  // config.json
  c.chunk_size = json_int(j, cf, "chunk_size", 50);
  c.n_action_steps = json_int(j, cf, "n_action_steps", c.chunk_size);
  c.num_steps = json_int(j, cf, "num_steps", json_int(j, cf, "num_inference_steps", 10));
  c.tokenizer_max_length = json_int(j, cf, "tokenizer_max_length", 48);
  c.min_period = json_double(j, cf, "min_period", 4e-3);
  c.max_period = json_double(j, cf, "max_period", 4.0);
  for (const char* key : {"max_state_dim", "max_action_dim"}) {
    const std::int64_t stored = std::string(key) == "max_state_dim" ? c.max_state_dim : c.max_action_dim;
    if (j.contains(key) && json_int(j, cf, key, stored) != stored)
      fail(cf, std::string("field '") + key + "' = " + j[key].dump() + ", but model.safetensors has " +
                   std::to_string(stored) + " (state_proj / action_in_proj input width)");
  }
  if (j.contains("empty_cameras") && j["empty_cameras"].is_number_integer() && j["empty_cameras"].get<std::int64_t>() != 0)
    fail(cf, "field 'empty_cameras' = " + j["empty_cameras"].dump() + ", expected 0 (empty cameras are not added)");
  for (const char* key : {"resize_imgs_with_padding", "image_resolution"}) {
    if (!j.contains(key) || j[key].is_null()) continue;
    const auto& r = j[key];
    if (!r.is_array() || r.size() != 2 || !r[0].is_number_integer() || !r[1].is_number_integer() ||
        r[0].get<std::int64_t>() != c.vision.image_size || r[1].get<std::int64_t>() != c.vision.image_size)
      fail(cf, std::string("field '") + key + "' = " + r.dump() + ", expected [" + std::to_string(c.vision.image_size) +
                   ", " + std::to_string(c.vision.image_size) + "] (the vision tower's side, from position_embedding)");
  }
  // features
  auto features = [&](const char* member) -> const ojson& {
    if (!j.contains(member) || !j[member].is_object()) fail(cf, std::string("field '") + member + "': expected an object");
    return j[member];
  };
  c.camera_keys.clear();
  bool have_state = false;
  for (auto it = features("input_features").begin(); it != features("input_features").end(); ++it) {
    const auto& f = it.value();
    const std::string where = std::string("input_features.") + it.key();
    if (!f.is_object() || !f.contains("type") || !f["type"].is_string()) fail(cf, where + ": expected {type, shape}");
    const std::string type = f["type"].get<std::string>();
    if (type == "VISUAL") {
      c.camera_keys.push_back(it.key());
    } else if (type == "STATE") {
      if (!f.contains("shape") || !f["shape"].is_array() || f["shape"].size() != 1 || !f["shape"][0].is_number_integer())
        fail(cf, where + ".shape: expected [state_dim]");
      c.state_key = it.key();
      c.state_dim = f["shape"][0].get<std::int64_t>();
      have_state = true;
    }
  }
  if (c.camera_keys.empty()) fail(cf, "input_features: no VISUAL feature (Pi0 needs at least one camera)");
  if (!have_state) fail(cf, "input_features: no STATE feature");
  c.n_cameras = static_cast<std::int64_t>(c.camera_keys.size());
  bool have_action = false;
  for (auto it = features("output_features").begin(); it != features("output_features").end(); ++it) {
    const auto& f = it.value();
    if (!f.is_object() || !f.contains("type") || f["type"] != "ACTION") continue;
    if (!f.contains("shape") || !f["shape"].is_array() || f["shape"].size() != 1 || !f["shape"][0].is_number_integer())
      fail(cf, "output_features." + it.key() + ".shape: expected [action_dim]");
    c.action_key = it.key();
    c.action_dim = f["shape"][0].get<std::int64_t>();
    have_action = true;
  }
  if (!have_action) fail(cf, "output_features: no ACTION feature");
  if (j.contains("normalization_mapping") && j["normalization_mapping"].is_object()) {
    const auto& nm = j["normalization_mapping"];
    auto mode = [&](const char* type, NormMode def) {
      if (!nm.contains(type)) return def;
      if (!nm[type].is_string()) fail(cf, std::string("normalization_mapping.") + type + ": expected a string");
      try {
        return smolvla::parse_norm_mode(nm[type].get<std::string>(), cf + ": normalization_mapping." + type);
      } catch (const std::invalid_argument& e) {
        throw std::runtime_error(e.what());
      }
    };
    c.state_norm = mode("STATE", NormMode::kMeanStd);
    c.action_norm = mode("ACTION", NormMode::kMeanStd);
  }
  const auto problems = c.problems();
  if (!problems.empty()) fail(dir, "inconsistent checkpoint: " + problems[0]);
  return c;
}

std::vector<std::string> load_pi0_parameters(Pi0& policy, const std::map<std::string, at::Tensor>& tensors,
                                             bool* embed_from_lm_head) {
  std::map<std::string, std::pair<std::string, const at::Tensor*>> by_key;  // canonical -> (stored, tensor)
  for (const auto& kv : tensors) {
    const std::string c = canonical_key(kv.first);
    if (by_key.count(c))
      throw std::runtime_error("checkpoint: tensors '" + by_key[c].first + "' and '" + kv.first + "' both map to '" + c + "'");
    by_key[c] = {kv.first, &kv.second};
  }
  bool tied = false;
  if (!by_key.count(keys::kEmbedTokens) && by_key.count(keys::kLmHead)) {
    by_key[keys::kEmbedTokens] = by_key[keys::kLmHead];
    tied = true;
  }
  std::set<std::string> used;
  torch::NoGradGuard no_grad;
  for (auto& p : policy.named_parameters()) {
    auto it = by_key.find(p.first);
    if (it == by_key.end())
      throw std::runtime_error("checkpoint: missing tensor '" + p.first + "' (expected shape " +
                               shape_str(p.second.sizes().vec()) + ")");
    const at::Tensor& src = *it->second.second;
    if (src.sizes() != p.second.sizes())
      throw std::runtime_error("checkpoint: tensor '" + it->second.first + "' has shape " + shape_str(src.sizes().vec()) +
                               ", expected " + shape_str(p.second.sizes().vec()));
    p.second.copy_(src);
    used.insert(p.first);
  }
  if (tied) used.insert(keys::kLmHead);
  if (embed_from_lm_head) *embed_from_lm_head = tied;
  std::vector<std::string> unused;
  for (const auto& kv : by_key)
    if (!used.count(kv.first) && !(kv.first == keys::kEmbedTokens && tied)) unused.push_back(kv.first);
  return unused;
}

namespace {
// The SmolVLA-shaped view of the fields LeRobot's normaliser reader checks (feature keys, dims, modes).
smolvla::SmolVLAConfig normaliser_view(const Pi0Config& c) {
  smolvla::SmolVLAConfig v;
  v.state_key = c.state_key;
  v.action_key = c.action_key;
  v.state_dim = c.state_dim;
  v.action_dim = c.action_dim;
  v.state_norm = c.state_norm;
  v.action_norm = c.action_norm;
  return v;
}
}  // namespace

std::unique_ptr<Pi0> load_pi0(const std::string& dir, Pi0LoadReport* report) {
  const Pi0Config config = read_pi0_config(dir);
  auto policy = std::make_unique<Pi0>(config, 0);
  const std::string sf = (fs::path(dir) / "model.safetensors").string();
  const auto st = io::read_safetensors(sf);
  for (const auto& kv : st.tensors) {
    std::int64_t bad = 0;
    for (float x : kv.second.data) bad += std::isfinite(x) ? 0 : 1;
    if (bad > 0) fail(sf, "tensor '" + kv.first + "': " + std::to_string(bad) + " non-finite values; expected finite weights");
  }
  std::vector<std::string> unused;
  bool tied = false;
  try {
    unused = load_pi0_parameters(*policy, to_tensors(st), &tied);
  } catch (const std::runtime_error& e) {
    fail(sf, e.what());
  }
  static_cast<smolvla::NormalizerStats&>(policy->normalizer()) =
      smolvla::read_normalizer_stats(dir, normaliser_view(config));
  if (report) {
    report->unused_keys = unused;
    report->n_tensors = static_cast<std::int64_t>(st.tensors.size());
    report->embed_from_lm_head = tied;
    report->dtype_counts.clear();
    for (const auto& kv : st.tensors) ++report->dtype_counts[kv.second.dtype];
  }
  return policy;
}

namespace {

void write_json(const fs::path& path, const ojson& j) {
  std::ofstream f(path);
  if (!f) fail(path.string(), "cannot open for writing");
  f << j.dump(2) << "\n";
  if (!f) fail(path.string(), "write error");
}

ojson feature(const char* type, std::vector<std::int64_t> shape) {
  ojson f = ojson::object();
  f["type"] = type;
  f["shape"] = shape;
  return f;
}

std::string num(double x) {
  std::ostringstream os;
  os.precision(17);
  os << x;
  return os.str();
}

}  // namespace

void save_pi0(const Pi0& policy, const std::string& dir, const Pi0SaveOptions& o) {
  const fs::path root(dir);
  fs::create_directories(root);
  const Pi0Config& c = policy.config();
  std::map<std::string, io::StTensor> tensors;
  for (const auto& p : policy.named_parameters()) {
    std::string key = p.first;
    if (o.tied_embedding && key == keys::kEmbedTokens) key = keys::kLmHead;
    if (o.legacy_time_mlp_names && starts_with(key, "model.action_time_mlp_")) key = "model." + key.substr(13);
    if (!o.model_prefix) key = key.substr(6);
    tensors[key] = from_tensor(p.second, o.bf16 ? "BF16" : "F32");
  }
  std::map<std::string, std::string> meta{{"format", "pt"}};
  if (o.guard_metadata) {
    meta["guard.vision.n_heads"] = std::to_string(c.vision.n_heads);
    meta["guard.vision.layer_norm_eps"] = num(c.vision.layer_norm_eps);
    meta["guard.text.head_dim"] = std::to_string(c.text.head_dim);
    meta["guard.expert.head_dim"] = std::to_string(c.expert.head_dim);
    meta["guard.rms_norm_eps"] = num(c.text.rms_norm_eps);
  }
  io::write_safetensors((root / "model.safetensors").string(), tensors, meta);

  const auto S = c.vision.image_size;
  ojson in = ojson::object();
  for (const auto& k : c.camera_keys) in[k] = feature("VISUAL", {3, S, S});
  in[c.state_key] = feature("STATE", {c.state_dim});
  ojson out = ojson::object();
  out[c.action_key] = feature("ACTION", {c.action_dim});
  auto mode_of = [&](const std::string& key) {
    auto it = policy.normalizer().features.find(key);
    return it == policy.normalizer().features.end() ? NormMode::kIdentity : it->second.mode;
  };
  ojson nm = ojson::object();
  nm["VISUAL"] = "IDENTITY";
  nm["STATE"] = smolvla::norm_mode_name(mode_of(c.state_key));
  nm["ACTION"] = smolvla::norm_mode_name(mode_of(c.action_key));
  ojson cfg = ojson::object();
  cfg["type"] = "pi0";
  cfg["n_obs_steps"] = 1;
  cfg["input_features"] = in;
  cfg["output_features"] = out;
  cfg["normalization_mapping"] = nm;
  cfg["chunk_size"] = c.chunk_size;
  cfg["n_action_steps"] = c.n_action_steps;
  cfg["max_state_dim"] = c.max_state_dim;
  cfg["max_action_dim"] = c.max_action_dim;
  cfg["resize_imgs_with_padding"] = {S, S};
  cfg["empty_cameras"] = 0;
  cfg["tokenizer_max_length"] = c.tokenizer_max_length;
  cfg["num_steps"] = c.num_steps;
  cfg["min_period"] = c.min_period;
  cfg["max_period"] = c.max_period;
  write_json(root / "config.json", cfg);

  std::string tokenizer_name = kPaligemmaTokenizerName;
  if (!o.tokenizer_model.empty()) {
    // (a finished run saved again: the model may already be this very file)
    std::error_code same_ec;
    if (!fs::exists(root / "tokenizer.model") || !fs::equivalent(o.tokenizer_model, root / "tokenizer.model", same_ec))
      fs::copy_file(o.tokenizer_model, root / "tokenizer.model", fs::copy_options::overwrite_existing);
    tokenizer_name = ".";
  }
  // The normaliser, in the processor layout LeRobot writes (as save_smolvla does).
  std::map<std::string, io::StTensor> stats;
  for (const auto& kv : policy.normalizer().flat())
    stats[kv.first] = {"F32", {static_cast<std::int64_t>(kv.second.size())}, kv.second};
  ojson all = in;
  all[c.action_key] = feature("ACTION", {c.action_dim});
  auto norm_cfg = [&](const ojson& f) {
    ojson n = ojson::object();
    n["eps"] = policy.normalizer().eps;
    n["features"] = f;
    n["norm_map"] = nm;
    return n;
  };
  auto step = [](const char* registry, ojson config, const std::string& state_file = "") {
    ojson s = ojson::object();
    s["registry_name"] = registry;
    s["config"] = std::move(config);
    if (!state_file.empty()) s["state_file"] = state_file;
    return s;
  };
  ojson tok = ojson::object();
  tok["tokenizer_name"] = tokenizer_name;
  tok["max_length"] = c.tokenizer_max_length;
  tok["task_key"] = "task";
  tok["padding_side"] = "right";
  tok["padding"] = "max_length";
  tok["truncation"] = true;
  const std::string pre_state = "policy_preprocessor_step_4_normalizer_processor.safetensors";
  const std::string post_state = "policy_postprocessor_step_0_unnormalizer_processor.safetensors";
  io::write_safetensors((root / pre_state).string(), stats);
  io::write_safetensors((root / post_state).string(), stats);
  ojson pre = ojson::object();
  pre["name"] = "policy_preprocessor";
  pre["steps"] = ojson::array({step("rename_observations_processor", ojson{{"rename_map", ojson::object()}}),
                               step("to_batch_processor", ojson::object()),
                               step("pi0_new_line_processor", ojson::object()), step("tokenizer_processor", tok),
                               step("normalizer_processor", norm_cfg(all), pre_state)});
  write_json(root / "policy_preprocessor.json", pre);
  ojson post = ojson::object();
  post["name"] = "policy_postprocessor";
  post["steps"] = ojson::array({step("unnormalizer_processor", norm_cfg(out), post_state)});
  write_json(root / "policy_postprocessor.json", post);
}

std::unique_ptr<Pi0> write_random_pi0(const std::string& dir, const Pi0Config& config, std::uint64_t seed,
                                      const Pi0SaveOptions& options) {
  auto policy = std::make_unique<Pi0>(config, seed);
  std::mt19937_64 rng(seed ^ 0x9e3779b97f4a7c15ull);
  std::uniform_real_distribution<float> mean(-1.0f, 1.0f), std_(0.5f, 2.0f);
  auto stats = [&](std::int64_t dim) {
    smolvla::FeatureStats f;
    f.mode = NormMode::kMeanStd;
    for (std::int64_t i = 0; i < dim; ++i) {
      f.stats["mean"].push_back(mean(rng));
      f.stats["std"].push_back(std_(rng));
    }
    return f;
  };
  policy->normalizer().features[config.state_key] = stats(config.state_dim);
  policy->normalizer().features[config.action_key] = stats(config.action_dim);
  save_pi0(*policy, dir, options);
  return policy;
}

std::string find_pi0_tokenizer(const std::string& dir) {
  const fs::path root(dir);
  std::error_code ec;
  for (const auto& p : {root / "tokenizer.model", root / "tokenizer" / "tokenizer.model"})
    if (fs::is_regular_file(p, ec)) return p.string();
  fail(dir, std::string("no sentencepiece tokenizer: expected tokenizer.model or tokenizer/tokenizer.model (LeRobot's "
                        "pi0 folders name the hub repo ") +
                kPaligemmaTokenizerName + " instead; put its tokenizer.model there)");
}

}  // namespace pi0
}  // namespace guard
