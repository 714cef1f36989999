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
#include "policies/smolvla/checkpoint_keys.h"

namespace guard {
namespace smolvla {

namespace fs = std::filesystem;
using checkpoint_keys::canonical;
using checkpoint_keys::kExpert;
using checkpoint_keys::shape_str;

namespace {

[[noreturn]] void fail(const std::string& file, const std::string& msg) { throw std::runtime_error(file + ": " + msg); }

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

}  // namespace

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
  // The processor files' statistics (torch-free, checkpoint_config.cpp), after the weights as before.
  static_cast<NormalizerStats&>(policy->normalizer()) = read_normalizer_stats(dir, config);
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

// Written in insertion order (nlohmann::ordered_json): the cameras of
// input_features stay in the policy's camera order, which is the order LeRobot
// (and read_smolvla_config) gives the camera blocks of the prefix.
using ojson = nlohmann::ordered_json;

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

  const auto S = c.prefix.vision.image_size;
  ojson in = ojson::object();
  for (const auto& k : c.camera_keys) in[k] = feature("VISUAL", {3, S, S});
  in[c.state_key] = feature("STATE", {c.state_dim});
  ojson out = ojson::object();
  out[c.action_key] = feature("ACTION", {c.action_dim});
  // The normaliser's own modes win over the config's (they are what the state files hold).
  // A feature the normaliser does not hold is not normalised: IDENTITY (not the
  // config's default), so that the folder loads back as it ran.
  auto mode_of = [&](const std::string& key) {
    auto it = policy.normalizer().features.find(key);
    return it == policy.normalizer().features.end() ? NormMode::kIdentity : it->second.mode;
  };
  ojson nm = ojson::object();
  nm["VISUAL"] = "IDENTITY";
  nm["STATE"] = norm_mode_name(mode_of(c.state_key));
  nm["ACTION"] = norm_mode_name(mode_of(c.action_key));
  ojson cfg = ojson::object();
  cfg["type"] = "smolvla";
  cfg["n_obs_steps"] = 1;
  cfg["input_features"] = in;
  cfg["output_features"] = out;
  cfg["normalization_mapping"] = nm;
  cfg["chunk_size"] = c.expert.chunk_size;
  cfg["n_action_steps"] = c.n_action_steps;
  cfg["max_state_dim"] = c.prefix.max_state_dim;
  cfg["max_action_dim"] = c.expert.max_action_dim;
  cfg["resize_imgs_with_padding"] = {S, S};
  cfg["empty_cameras"] = 0;
  cfg["adapt_to_pi_aloha"] = false;
  cfg["use_delta_joint_actions_aloha"] = false;
  cfg["tokenizer_max_length"] = c.tokenizer_max_length;
  cfg["num_steps"] = c.num_steps;
  cfg["vlm_model_name"] = kSmolVlmName;
  cfg["num_vlm_layers"] = c.prefix.text.n_layers;
  cfg["num_expert_layers"] = c.expert.n_layers;
  cfg["self_attn_every_n_layers"] = c.expert.self_attn_every_n_layers;
  cfg["expert_width_multiplier"] = static_cast<double>(c.expert.width) / static_cast<double>(c.prefix.text.width);
  cfg["attention_mode"] = "cross_attn";
  cfg["min_period"] = c.expert.min_period;
  cfg["max_period"] = c.expert.max_period;
  cfg["add_image_special_tokens"] = false;
  cfg["pad_language_to"] = "max_length";
  write_json(root / "config.json", cfg);

  // The tokenizer, when given, in LeRobot's newer layout (DIR/tokenizer/, named "tokenizer").
  std::string tokenizer_name = kSmolVlmName;
  if (!options.tokenizer_json.empty()) {
    fs::create_directories(root / "tokenizer");
    const fs::path tp = root / "tokenizer" / "tokenizer.json";
    std::ofstream f(tp);
    f << options.tokenizer_json << "\n";
    if (!f) fail(tp.string(), "write error");
    tokenizer_name = "tokenizer";
  }

  // LeRobot's SmolVLA pipelines (processor_smolvla.py), step for step:
  //   pre:  rename_observations_processor, to_batch_processor, smolvla_new_line_processor,
  //         tokenizer_processor, device_processor, normalizer_processor (state file)
  //   post: unnormalizer_processor (state file), device_processor
  // A state file is named "<pipeline>_step_<index>_<registry_name>.safetensors".
  std::map<std::string, io::StTensor> stats;
  for (const auto& kv : policy.normalizer().flat()) stats[kv.first] = {"F32", {static_cast<std::int64_t>(kv.second.size())}, kv.second};
  ojson all_features = in;
  all_features[c.action_key] = feature("ACTION", {c.action_dim});
  auto norm_cfg = [&](const ojson& features) {
    ojson j = ojson::object();
    j["eps"] = policy.normalizer().eps;
    j["features"] = features;
    j["norm_map"] = nm;
    return j;
  };
  auto step = [](const char* registry, ojson config, const std::string& state_file = "") {
    ojson s = ojson::object();
    s["registry_name"] = registry;
    s["config"] = std::move(config);
    if (!state_file.empty()) s["state_file"] = state_file;
    return s;
  };
  auto device = [](const char* where) {
    ojson d = ojson::object();
    d["device"] = where;
    d["float_dtype"] = nullptr;
    return d;
  };
  ojson rename = ojson::object();
  rename["rename_map"] = ojson::object();
  ojson tok = ojson::object();
  tok["tokenizer_name"] = tokenizer_name;
  tok["max_length"] = c.tokenizer_max_length;
  tok["task_key"] = "task";
  tok["padding_side"] = "right";
  tok["padding"] = "max_length";
  tok["truncation"] = true;
  const std::string pre_state = "policy_preprocessor_step_5_normalizer_processor.safetensors";
  const std::string post_state = "policy_postprocessor_step_0_unnormalizer_processor.safetensors";
  io::write_safetensors((root / pre_state).string(), stats);
  io::write_safetensors((root / post_state).string(), stats);
  ojson pre = ojson::object();
  pre["name"] = "policy_preprocessor";
  pre["steps"] = ojson::array({step("rename_observations_processor", rename), step("to_batch_processor", ojson::object()),
                               step("smolvla_new_line_processor", ojson::object()), step("tokenizer_processor", tok),
                               step("device_processor", device("cpu")),
                               step("normalizer_processor", norm_cfg(all_features), pre_state)});
  write_json(root / "policy_preprocessor.json", pre);
  ojson post = ojson::object();
  post["name"] = "policy_postprocessor";
  post["steps"] = ojson::array({step("unnormalizer_processor", norm_cfg(out), post_state), step("device_processor", device("cpu"))});
  write_json(root / "policy_postprocessor.json", post);
}

}  // namespace smolvla
}  // namespace guard
