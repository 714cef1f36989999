#include "guard/probe/saliency.h"

#include <torch/torch.h>

#include <sstream>
#include <stdexcept>

#include "guard/core/flow_sampler.h"

namespace guard {

at::Tensor position_saliency(const std::vector<at::Tensor>& grad_keys,
                             const std::vector<at::Tensor>& grad_values) {
  if (grad_keys.empty()) throw std::invalid_argument("position_saliency: no layers");
  at::Tensor sq;  // (N) sum of squares
  for (const auto* grads : {&grad_keys, &grad_values}) {
    for (const auto& g : *grads) {
      auto s = g.pow(2).sum({0, 1, 3});
      sq = sq.defined() ? sq + s : s;
    }
  }
  return sq.sqrt();
}

SaliencyPass saliency_pass(FlowActionHead& head, const KVCache& cache, const at::Tensor& noise,
                           int n_steps, int grad_steps, ProbeWarnings* warnings) {
  if (cache.batch() != 1) {
    std::ostringstream os;
    os << "saliency_pass: the cache has batch " << cache.batch() << ", expected 1 (one observation)";
    throw std::invalid_argument(os.str());
  }
  if (grad_steps < 1 || grad_steps > n_steps) {
    std::ostringstream os;
    os << "saliency_pass: grad_steps = " << grad_steps << ", expected 1.." << n_steps;
    throw std::invalid_argument(os.str());
  }
  torch::AutoGradMode enable_grad(true);
  KVCache leaves = cache.detached_leaves();
  at::Tensor actions = sample_flow(head, leaves, noise, n_steps, grad_steps);
  at::Tensor phi = executed_actions(head, actions).flatten().norm();  // padding dims excluded

  std::vector<at::Tensor> inputs;
  inputs.reserve(2 * leaves.keys.size());
  for (auto& k : leaves.keys) inputs.push_back(k);
  for (auto& v : leaves.values) inputs.push_back(v);

  SaliencyPass out;
  out.grad_steps = grad_steps;
  out.actions = actions.detach();
  const bool zero_action = phi.item<double>() == 0.0;
  if (zero_action && warnings) ++warnings->zero_action_norm;
  if (!phi.requires_grad() || zero_action) {
    // The chunk does not depend on the cache at all (or Phi has no gradient).
    out.saliency = torch::zeros({cache.n_positions()}, torch::kFloat);
    return out;
  }
  auto grads = torch::autograd::grad({phi}, inputs, /*grad_outputs=*/{}, /*retain_graph=*/false,
                                     /*create_graph=*/false, /*allow_unused=*/true);
  const std::size_t L = leaves.keys.size();
  std::vector<at::Tensor> gk(L), gv(L);
  for (std::size_t l = 0; l < L; ++l) {
    gk[l] = grads[l].defined() ? grads[l] : torch::zeros_like(leaves.keys[l]);
    gv[l] = grads[L + l].defined() ? grads[L + l] : torch::zeros_like(leaves.values[l]);
    for (auto* g : {&gk[l], &gv[l]}) {
      auto bad = ~torch::isfinite(*g);
      const auto n_bad = bad.sum().item<std::int64_t>();
      if (n_bad > 0) {
        if (warnings) warnings->nonfinite_saliency += n_bad;
        *g = g->masked_fill(bad, 0.0);
      }
    }
  }
  out.saliency = position_saliency(gk, gv).detach();
  out.grad_keys = std::move(gk);
  out.grad_values = std::move(gv);
  return out;
}

}  // namespace guard
