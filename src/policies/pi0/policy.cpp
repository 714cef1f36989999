#include "guard/policies/pi0/policy.h"

#include <torch/torch.h>

#include <sstream>
#include <stdexcept>

#include "guard/core/flow_sampler.h"

namespace guard {
namespace pi0 {

Pi0::Pi0(const Pi0Config& config, std::uint64_t seed) : config_(config) {
  config.validate();
  prefix_ = std::make_unique<Pi0Prefix>(config, seed);
  expert_ = std::make_unique<Pi0Expert>(config, seed + 1);
}

Pi0::~Pi0() = default;

const Pi0Config& Pi0::config() const { return config_; }
Pi0Prefix& Pi0::prefix() { return *prefix_; }
Pi0Expert& Pi0::expert() { return *expert_; }
Normalizer& Pi0::normalizer() { return normalizer_; }
const Normalizer& Pi0::normalizer() const { return normalizer_; }

Pi0PrefixOutput Pi0::encode(const Pi0Inputs& inputs) { return prefix_->forward(inputs); }

Pi0Head Pi0::head(const at::Tensor& state) { return Pi0Head(*expert_, state); }

at::Tensor Pi0::sample(const KVCache& cache, const at::Tensor& state, const at::Tensor& noise) {
  Pi0Head h(*expert_, state);
  return sample_flow(h, cache, noise, static_cast<int>(config_.num_steps));
}

at::Tensor Pi0::unnormalize_actions(const at::Tensor& chunk) const {
  return normalizer_.unnormalize(config_.action_key, chunk.narrow(-1, 0, config_.action_dim));
}

at::Tensor Pi0::normalize_state(const at::Tensor& state) const {
  if (!state.defined() || state.dim() != 2 || state.size(1) != config_.state_dim) {
    std::ostringstream os;
    os << "pi0: state has shape " << (state.defined() ? state.sizes() : at::IntArrayRef{}) << ", expected [B, "
       << config_.state_dim << "]";
    throw std::invalid_argument(os.str());
  }
  auto s = normalizer_.normalize(config_.state_key, state.to(torch::kFloat));
  return torch::constant_pad_nd(s, {0, config_.max_state_dim - config_.state_dim});
}

std::vector<std::pair<std::string, at::Tensor>> Pi0::named_parameters() const {
  auto out = prefix_->named_parameters();
  for (auto& p : expert_->named_parameters()) out.push_back(p);
  return out;
}

std::int64_t Pi0::parameter_count() const { return prefix_->parameter_count() + expert_->parameter_count(); }

void Pi0::set_trainable(bool trainable) {
  prefix_->set_trainable(trainable);
  expert_->set_trainable(trainable);
}

}  // namespace pi0
}  // namespace guard
