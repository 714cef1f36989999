#include "guard/core/flow_sampler.h"

#include <ATen/CPUGeneratorImpl.h>
#include <torch/torch.h>

#include <sstream>
#include <stdexcept>

namespace guard {

at::Tensor executed_actions(const FlowActionHead& head, const at::Tensor& x) {
  const std::int64_t a = head.executed_action_dim(), A = head.action_dim();
  if (a < 1 || a > A) {
    std::ostringstream os;
    os << "executed_actions: the head executes " << a << " of its " << A << " action dimensions, expected 1.." << A;
    throw std::invalid_argument(os.str());
  }
  if (x.dim() < 1 || x.size(-1) != A) {
    std::ostringstream os;
    os << "executed_actions: tensor of shape " << x.sizes() << ", expected the head's " << A << " action dimensions last";
    throw std::invalid_argument(os.str());
  }
  return a == A ? x : x.narrow(-1, 0, a);
}

double flow_step_time(int k, int n_steps) { return 1.0 - static_cast<double>(k) / n_steps; }

at::Tensor sample_flow(FlowActionHead& head, const KVCache& cache, const at::Tensor& noise,
                       int n_steps, int n_grad_steps) {
  if (n_steps < 1) throw std::invalid_argument("sample_flow: n_steps must be >= 1");
  if (n_grad_steps < 0 || n_grad_steps > n_steps) {
    std::ostringstream os;
    os << "sample_flow: n_grad_steps = " << n_grad_steps << ", expected 0.." << n_steps;
    throw std::invalid_argument(os.str());
  }
  if (noise.dim() != 3 || noise.size(0) != cache.batch() || noise.size(1) != head.chunk_size() ||
      noise.size(2) != head.action_dim()) {
    std::ostringstream os;
    os << "sample_flow: noise has shape " << noise.sizes() << ", expected [" << cache.batch() << ", "
       << head.chunk_size() << ", " << head.action_dim() << "]";
    throw std::invalid_argument(os.str());
  }
  const double dt = -1.0 / n_steps;
  const std::int64_t B = noise.size(0);
  at::Tensor x = noise;
  const int first_grad = n_steps - n_grad_steps;
  {
    torch::NoGradGuard no_grad;
    for (int k = 0; k < first_grad; ++k) {
      auto t = torch::full({B}, flow_step_time(k, n_steps), noise.options());
      x = x + dt * head.velocity(x, t, cache, nullptr);
    }
  }
  for (int k = first_grad; k < n_steps; ++k) {
    auto t = torch::full({B}, flow_step_time(k, n_steps), noise.options());
    x = x + dt * head.velocity(x, t, cache, nullptr);
  }
  return x;
}

at::Tensor gaussian_noise(const std::vector<std::int64_t>& shape, std::uint64_t seed) {
  auto gen = at::detail::createCPUGenerator(seed);
  return torch::randn(shape, gen, torch::kFloat);
}

}  // namespace guard
