#include "guard/core/problems.h"
#include "guard/policies/smolvla/policy.h"

#include <torch/torch.h>

#include <cmath>
#include <sstream>
#include <stdexcept>

#include "guard/core/flow_sampler.h"

namespace guard {
namespace smolvla {

// ---- normalizer ----

NormMode parse_norm_mode(const std::string& s, const std::string& where) {
  if (s == "IDENTITY") return NormMode::kIdentity;
  if (s == "MEAN_STD") return NormMode::kMeanStd;
  if (s == "MIN_MAX") return NormMode::kMinMax;
  if (s == "QUANTILES") return NormMode::kQuantiles;
  throw std::invalid_argument(where + ": normalization mode '" + s +
                              "', expected IDENTITY, MEAN_STD, MIN_MAX or QUANTILES");
}

const char* norm_mode_name(NormMode m) {
  switch (m) {
    case NormMode::kIdentity: return "IDENTITY";
    case NormMode::kMeanStd: return "MEAN_STD";
    case NormMode::kMinMax: return "MIN_MAX";
    case NormMode::kQuantiles: return "QUANTILES";
  }
  return "IDENTITY";
}

namespace {

std::pair<const char*, const char*> stat_names(NormMode m) {
  switch (m) {
    case NormMode::kMeanStd: return {"mean", "std"};
    case NormMode::kMinMax: return {"min", "max"};
    case NormMode::kQuantiles: return {"q01", "q99"};
    default: return {nullptr, nullptr};
  }
}

}  // namespace

namespace {

// The two statistics (mean/std, min/max or q01/q99) of `feature` as tensors,
// checked against x's last dimension; false when the feature passes through.
bool feature_stats(const std::map<std::string, FeatureStats>& features, const std::string& feature,
                   const at::Tensor& x, NormMode* mode, at::Tensor* a, at::Tensor* b) {
  auto it = features.find(feature);
  if (it == features.end() || it->second.mode == NormMode::kIdentity) return false;
  const auto names = stat_names(it->second.mode);
  *mode = it->second.mode;
  *a = torch::tensor(it->second.stats.at(names.first));
  *b = torch::tensor(it->second.stats.at(names.second));
  if (x.size(-1) != a->size(0))
    throw std::invalid_argument("normalizer: feature '" + feature + "' has " + std::to_string(x.size(-1)) +
                                " values, statistics have " + std::to_string(a->size(0)));
  return true;
}

}  // namespace

at::Tensor Normalizer::normalize(const std::string& feature, const at::Tensor& x) const {
  NormMode mode;
  at::Tensor a, b;
  if (!feature_stats(features, feature, x, &mode, &a, &b)) return x;
  if (mode == NormMode::kMeanStd) return (x - a) / (b + eps);
  return 2.0 * (x - a) / (b - a + eps) - 1.0;
}

at::Tensor Normalizer::unnormalize(const std::string& feature, const at::Tensor& x) const {
  NormMode mode;
  at::Tensor a, b;
  if (!feature_stats(features, feature, x, &mode, &a, &b)) return x;
  // LeRobot's inverse leaves eps out.
  if (mode == NormMode::kMeanStd) return x * b + a;
  return (x + 1.0) * 0.5 * (b - a) + a;
}

std::vector<std::string> Normalizer::problems() const {
  std::vector<std::string> out;
  if (!std::isfinite(eps) || eps < 0) out.push_back("normalizer: eps = " + std::to_string(eps) + ", expected a finite number >= 0");
  auto num = [](float v) {
    std::ostringstream os;
    os << v;
    return os.str();
  };
  for (const auto& kv : features) {
    const auto names = stat_names(kv.second.mode);
    if (!names.first) continue;
    bool complete = true;
    for (const char* n : {names.first, names.second}) {
      auto s = kv.second.stats.find(n);
      if (s == kv.second.stats.end()) {
        out.push_back("normalizer: feature '" + kv.first + "' (" + norm_mode_name(kv.second.mode) + ") lacks '" +
                      kv.first + "." + n + "'");
        complete = false;
        continue;
      }
      for (std::size_t i = 0; i < s->second.size(); ++i)
        if (!std::isfinite(s->second[i])) {
          out.push_back("normalizer: " + kv.first + "." + n + "[" + std::to_string(i) + "] = " + num(s->second[i]) +
                        ", expected a finite value");
          complete = false;
          break;
        }
    }
    if (!complete) continue;
    const auto& a = kv.second.stats.at(names.first);
    const auto& b = kv.second.stats.at(names.second);
    if (a.size() != b.size()) {
      out.push_back("normalizer: '" + kv.first + "." + names.first + "' and '" + kv.first + "." + names.second +
                    "' differ in size (" + std::to_string(a.size()) + " and " + std::to_string(b.size()) + ")");
      continue;
    }
    // The divisor of each mode must be positive: std for MEAN_STD, max - min
    // (q99 - q01) for MIN_MAX (QUANTILES); a zero would divide by eps alone.
    for (std::size_t i = 0; i < a.size(); ++i) {
      const std::string at = "[" + std::to_string(i) + "]";
      if (kv.second.mode == NormMode::kMeanStd && !(b[i] > 0)) {
        out.push_back("normalizer: " + kv.first + ".std" + at + " = " + num(b[i]) + ", expected > 0 (MEAN_STD divides by it)");
        break;
      }
      if (kv.second.mode != NormMode::kMeanStd && !(b[i] > a[i])) {
        out.push_back("normalizer: " + kv.first + "." + names.second + at + " = " + num(b[i]) + " is not above " + kv.first +
                      "." + names.first + at + " = " + num(a[i]) + ", expected " + names.second + " > " + names.first +
                      " (" + norm_mode_name(kv.second.mode) + " divides by " + names.second + " - " + names.first + ")");
        break;
      }
    }
  }
  return out;
}

std::map<std::string, std::vector<float>> Normalizer::flat() const {
  std::map<std::string, std::vector<float>> out;
  for (const auto& kv : features)
    for (const auto& s : kv.second.stats) out[kv.first + "." + s.first] = s.second;
  return out;
}

// ---- config ----

SmolVLAConfig SmolVLAConfig::smolvla_base(std::int64_t n_cameras) {
  SmolVLAConfig c;
  c.prefix.n_cameras = n_cameras;
  c.camera_keys.clear();
  for (std::int64_t i = 0; i < n_cameras; ++i) c.camera_keys.push_back("observation.images.camera" + std::to_string(i + 1));
  return c;
}

SmolVLAConfig SmolVLAConfig::tiny() {
  SmolVLAConfig c;
  auto& v = c.prefix.vision;
  v.image_size = 32;
  v.patch_size = 8;
  v.width = 32;
  v.n_layers = 2;
  v.n_heads = 2;
  v.mlp_dim = 64;
  v.scale_factor = 2;  // 16 patches -> 4 tokens per camera
  auto& t = c.prefix.text;
  t.width = 64;
  t.n_layers = 4;
  t.n_heads = 4;
  t.n_kv_heads = 2;
  t.head_dim = 16;
  t.mlp_dim = 128;
  t.vocab_size = 64;
  c.prefix.n_cameras = 2;
  c.prefix.max_state_dim = 8;
  auto& e = c.expert;
  e.n_layers = 4;
  e.width = 48;
  e.n_heads = 4;
  e.n_kv_heads = 2;
  e.head_dim = 16;
  e.mlp_dim = 96;
  e.chunk_size = 6;
  e.max_action_dim = 8;
  c.num_steps = 10;
  c.n_action_steps = 6;
  c.tokenizer_max_length = 8;
  c.state_dim = 5;
  c.action_dim = 4;
  return c;
}

std::vector<std::string> SmolVLAConfig::problems() const {
  auto out = prefix.problems();
  for (auto& p : expert.problems()) out.push_back(p);
  auto check = [&](bool ok, const std::string& msg) {
    if (!ok) out.push_back("smolvla config: " + msg);
  };
  const auto& t = prefix.text;
  check(expert.n_layers == t.n_layers, "expert.n_layers (" + std::to_string(expert.n_layers) +
                                           ") must equal the kept VLM layers (" + std::to_string(t.n_layers) + ")");
  check(expert.n_kv_heads == t.n_kv_heads && expert.head_dim == t.head_dim,
        "expert KV heads x head_dim must equal the VLM's (the cache is shared)");
  check(num_steps > 0, "num_steps must be > 0");
  check(n_action_steps > 0 && n_action_steps <= expert.chunk_size, "n_action_steps must be in 1..chunk_size");
  check(tokenizer_max_length > 0, "tokenizer_max_length must be > 0");
  check(state_dim > 0 && state_dim <= prefix.max_state_dim, "state_dim must be in 1..max_state_dim");
  check(action_dim > 0 && action_dim <= expert.max_action_dim, "action_dim must be in 1..max_action_dim");
  check(static_cast<std::int64_t>(camera_keys.size()) == prefix.n_cameras,
        "camera_keys has " + std::to_string(camera_keys.size()) + " names for " + std::to_string(prefix.n_cameras) +
            " cameras");
  return out;
}

void SmolVLAConfig::validate() const { throw_if_problems(problems()); }

// ---- policy ----

SmolVLA::SmolVLA(const SmolVLAConfig& config, std::uint64_t seed) : config_(config) {
  config.validate();
  prefix_ = std::make_unique<VlmPrefix>(config.prefix, seed);
  ExpertConfig expert = config.expert;
  expert.executed_action_dim = config.action_dim;  // GUARD's probe reads the executed dims, not the padding
  expert_ = std::make_unique<ActionExpert>(expert, seed + 1);
}

SmolVLA::~SmolVLA() = default;

const SmolVLAConfig& SmolVLA::config() const { return config_; }
VlmPrefix& SmolVLA::prefix() { return *prefix_; }
ActionExpert& SmolVLA::expert() { return *expert_; }
Normalizer& SmolVLA::normalizer() { return normalizer_; }
const Normalizer& SmolVLA::normalizer() const { return normalizer_; }

PrefixOutput SmolVLA::encode(const PrefixInputs& inputs) { return prefix_->forward(inputs); }

at::Tensor SmolVLA::sample(const KVCache& cache, const at::Tensor& noise) {
  return sample_flow(*expert_, cache, noise, static_cast<int>(config_.num_steps));
}

at::Tensor SmolVLA::unnormalize_actions(const at::Tensor& chunk) const {
  return normalizer_.unnormalize(config_.action_key, chunk.narrow(-1, 0, config_.action_dim));
}

at::Tensor SmolVLA::normalize_state(const at::Tensor& state) const {
  if (state.dim() != 2 || state.size(1) != config_.state_dim) {
    std::ostringstream os;
    os << "smolvla: state has shape " << state.sizes() << ", expected [B, " << config_.state_dim << "]";
    throw std::invalid_argument(os.str());
  }
  auto s = normalizer_.normalize(config_.state_key, state.to(torch::kFloat));
  return torch::constant_pad_nd(s, {0, config_.prefix.max_state_dim - config_.state_dim});
}

std::vector<std::pair<std::string, at::Tensor>> SmolVLA::named_parameters() const {
  auto out = prefix_->named_parameters();
  for (auto& p : expert_->named_parameters()) out.push_back(p);
  return out;
}

std::int64_t SmolVLA::parameter_count() const { return prefix_->parameter_count() + expert_->parameter_count(); }

void SmolVLA::set_trainable(bool trainable) {
  prefix_->set_trainable(trainable);
  expert_->set_trainable(trainable);
}

}  // namespace smolvla
}  // namespace guard
