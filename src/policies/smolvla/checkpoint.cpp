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
using json = nlohmann::json;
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
