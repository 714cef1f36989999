#include "guard/probe/diagnostics.h"

#include <torch/torch.h>

#include <sstream>
#include <stdexcept>

namespace guard {

namespace {
// Norms below this count as zero (float32 responses).
constexpr double kTinyNorm = 1e-12;
}  // namespace

double attention_entropy(const at::Tensor& probs, double eps) {
  if (probs.dim() != 3) {
    std::ostringstream os;
    os << "attention_entropy: probabilities have shape " << probs.sizes() << ", expected [heads, Q, N]";
    throw std::invalid_argument(os.str());
  }
  auto p = probs.to(torch::kDouble).mean(0);  // (Q, N)
  return -(p * (p + eps).log()).sum(1).mean().item<double>();
}

Diagnostics compute_diagnostics(const ProbeResponses& r, double eps, ProbeWarnings* warnings) {
  Diagnostics d;
  if (r.norm_plus < kTinyNorm && warnings) ++warnings->zero_response_norm;
  if (r.diff_lang < kTinyNorm && warnings) ++warnings->zero_language_diff;
  d.S = r.diff_both / (r.norm_plus + eps);
  d.B = r.diff_vis / (r.diff_lang + eps);
  d.E = attention_entropy(r.attention, eps);
  d.G = d.S / (d.E + eps);
  return d;
}

}  // namespace guard
