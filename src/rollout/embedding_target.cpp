#include "guard/rollout/embedding_target.h"

#include <torch/torch.h>

#include <stdexcept>

#include "guard/core/flow_sampler.h"

namespace guard::rollout {

EmbeddingProbe embedding_probe(LoopPolicy& policy, const EncodedObservation& enc, const at::Tensor& noise,
                               const at::Tensor& actions, const at::Tensor& xi, const ProbeConfig& cfg,
                               const SaliencyPass* kv_pass) {
  if (!policy.supports_embedding_target() || !enc.embeddings.defined())
    throw std::invalid_argument("embedding_probe: the policy does not expose its prefix embeddings");
  if (cfg.selection == SelectionMode::kRandom)
    throw std::invalid_argument("embedding_probe: selection must be top or least");
  const auto& kinds = enc.cache.kinds;
  EmbeddingProbe out;
  // Saliency through the expert chain and the VLM.
  {
    torch::AutoGradMode grad(true);
    auto e = enc.embeddings.detach().clone().requires_grad_(true);  // (1, N, E)
    KVCache cache = policy.cache_from_embeddings(e, kinds);
    at::Tensor g;
    const bool reuse = kv_pass && !kv_pass->grad_keys.empty() && kv_pass->grad_steps == cfg.grad_steps() &&
                       kv_pass->grad_keys.size() == cache.keys.size();
    if (reuse) {
      // dPhi/de = (dcache/de)^T dPhi/dcache
      std::vector<at::Tensor> outputs, grad_outputs;
      for (std::size_t l = 0; l < cache.keys.size(); ++l) {
        outputs.push_back(cache.keys[l]);
        grad_outputs.push_back(kv_pass->grad_keys[l]);
        outputs.push_back(cache.values[l]);
        grad_outputs.push_back(kv_pass->grad_values[l]);
      }
      g = torch::autograd::grad(outputs, {e}, grad_outputs, false, false, /*allow_unused=*/true)[0];
    } else {
      auto A = sample_flow(policy.head_for(enc), cache, noise, cfg.n_flow_steps, cfg.grad_steps());
      auto phi = executed_actions(policy.head_for(enc), A).flatten().norm();
      g = torch::autograd::grad({phi}, {e}, {}, false, false, /*allow_unused=*/true)[0];
    }
    out.saliency = g.defined() ? g[0].norm(2, -1).nan_to_num(0.0).detach() : torch::zeros({enc.embeddings.size(1)});
  }
  KVCache probe_cache;
  probe_cache.kinds = kinds;  // only the labels are used by select_salient
  out.selection = select_salient(out.saliency, probe_cache, cfg, nullptr);

  // [e, e^-vis, e^-lang, e^-both] through the VLM in one batch of 4.
  torch::NoGradGuard ng;
  auto e = enc.embeddings.detach();  // (1, N, E)
  auto mean_of = [&](TokenKind k) {
    auto idx = torch::tensor(probe_cache.positions(k), torch::kLong);
    return e.index_select(1, idx).mean(1, true);  // (1, 1, E)
  };
  auto mv = mean_of(TokenKind::kVisual), ml = mean_of(TokenKind::kLanguage);
  auto e4 = e.expand({4, -1, -1}).contiguous();
  auto iv = torch::tensor(out.selection.visual, torch::kLong);
  auto il = torch::tensor(out.selection.language, torch::kLong);
  for (int b : {1, 3}) e4[b].index_copy_(0, iv, mv[0].expand({iv.numel(), -1}));
  for (int b : {2, 3}) e4[b].index_copy_(0, il, ml[0].expand({il.numel(), -1}));
  KVCache cache4 = policy.cache_from_embeddings(e4, kinds);
  out.responses = counterfactual_probe(policy.head_for(enc), cache4, actions, xi, cfg.lambda_p);
  return out;
}

}  // namespace guard::rollout
