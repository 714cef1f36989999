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
  return counterfactual_probe_many(head, batch4, actions, xi, lambda_p)[0];
}

std::vector<ProbeResponses> counterfactual_probe_many(FlowActionHead& head, const KVCache& batch, const at::Tensor& actions,
                                                      const at::Tensor& xi, double lambda_p) {
  const std::int64_t rows = batch.batch();
  if (rows < 4 || (rows - 1) % 3 != 0) {
    std::ostringstream os;
    os << "counterfactual_probe: the cache has batch " << rows << ", expected 1 + 3P (original, then -vis, -lang, -both per selection)";
    throw std::invalid_argument(os.str());
  }
  torch::NoGradGuard no_grad;
  auto n_tilde = probe_input(actions, xi, lambda_p).expand({rows, -1, -1}).contiguous();  // (1 + 3P, H, A)
  auto t = torch::full({rows}, lambda_p, n_tilde.options());
  AttentionTap tap;
  // responses on the executed dimensions only: the padding never reaches the robot
  auto r = executed_actions(head, head.velocity(n_tilde, t, batch, &tap));  // (1 + 3P, H, a)
  if (!tap.probs.defined())
    throw std::logic_error("counterfactual_probe: the action head did not fill the attention tap");

  auto rd = r.to(torch::kDouble);
  const double norm_plus = rd[kOriginal].norm().item<double>();
  std::vector<ProbeResponses> out(static_cast<std::size_t>((rows - 1) / 3));
  for (std::size_t p = 0; p < out.size(); ++p) {
    const auto row = static_cast<std::int64_t>(3 * p);
    ProbeResponses& o = out[p];
    o.r_plus = r[kOriginal];
    o.r_vis = r[row + kMinusVisual];
    o.r_lang = r[row + kMinusLanguage];
    o.r_both = r[row + kMinusBoth];
    o.attention = tap.probs[kOriginal];
    o.norm_plus = norm_plus;
    o.diff_vis = (rd[kOriginal] - rd[row + kMinusVisual]).norm().item<double>();
    o.diff_lang = (rd[kOriginal] - rd[row + kMinusLanguage]).norm().item<double>();
    o.diff_both = (rd[kOriginal] - rd[row + kMinusBoth]).norm().item<double>();
  }
  return out;
}

}  // namespace guard
