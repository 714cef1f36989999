#include "guard/policies/smolvla/policy.h"

#include <torch/torch.h>

#include <cmath>
#include <sstream>
#include <stdexcept>

#include "guard/core/flow_sampler.h"

namespace guard {
namespace smolvla {

// ---- normalizer ----

// parse_norm_mode, norm_mode_name, NormalizerStats::problems() and flat() are in config.cpp (torch-free).

namespace {

// The two statistics (mean/std, min/max or q01/q99) of `feature` as tensors,
// checked against x's last dimension; false when the feature passes through.
bool feature_stats(const std::map<std::string, FeatureStats>& features, const std::string& feature,
                   const at::Tensor& x, NormMode* mode, at::Tensor* a, at::Tensor* b) {
  auto it = features.find(feature);
  if (it == features.end() || it->second.mode == NormMode::kIdentity) return false;
  const auto names = norm_stat_names(it->second.mode);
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

// ---- config: SmolVLAConfig is in config.cpp (torch-free) ----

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
