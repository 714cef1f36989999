#include "guard/probe/counterfactual_probe.h"

#include <torch/torch.h>

#include <sstream>
#include <stdexcept>

#include "guard/probe/ablation.h"

namespace guard {

at::Tensor probe_input(const at::Tensor& actions, const at::Tensor& xi, double lambda_p) {
  if (!actions.sizes().equals(xi.sizes())) {
    std::ostringstream os;
    os << "probe_input: probe noise has shape " << xi.sizes() << ", expected the chunk's " << actions.sizes();
    throw std::invalid_argument(os.str());
  }
  return (1.0 - lambda_p) * actions + lambda_p * xi;
}

ProbeResponses counterfactual_probe(FlowActionHead& head, const KVCache& batch4, const at::Tensor& actions,
                                    const at::Tensor& xi, double lambda_p) {
  if (batch4.batch() != 4) {
    std::ostringstream os;
    os << "counterfactual_probe: the cache has batch " << batch4.batch()
       << ", expected 4 (original, -vis, -lang, -both)";
    throw std::invalid_argument(os.str());
  }
  torch::NoGradGuard no_grad;
  auto n_tilde = probe_input(actions, xi, lambda_p).expand({4, -1, -1}).contiguous();  // (4, H, A)
  auto t = torch::full({4}, lambda_p, n_tilde.options());
  AttentionTap tap;
  auto r = head.velocity(n_tilde, t, batch4, &tap);  // (4, H, A)
  if (!tap.probs.defined())
    throw std::logic_error("counterfactual_probe: the action head did not fill the attention tap");

  ProbeResponses out;
  out.r_plus = r[kOriginal];
  out.r_vis = r[kMinusVisual];
  out.r_lang = r[kMinusLanguage];
  out.r_both = r[kMinusBoth];
  out.attention = tap.probs[kOriginal];
  auto rd = r.to(torch::kDouble);
  out.norm_plus = rd[kOriginal].norm().item<double>();
  out.diff_vis = (rd[kOriginal] - rd[kMinusVisual]).norm().item<double>();
  out.diff_lang = (rd[kOriginal] - rd[kMinusLanguage]).norm().item<double>();
  out.diff_both = (rd[kOriginal] - rd[kMinusBoth]).norm().item<double>();
  return out;
}

}  // namespace guard
