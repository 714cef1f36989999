// Tests of the data-parallel step (train_batch.h: run_units, unit_gradients): per-unit
// backward passes on worker threads against one backward through the whole graph (the second
// code path), bit-identical results for any worker count, unreached parameters, grad mode and
// errors in a worker.
#include <gtest/gtest.h>
#include <torch/torch.h>

#include <stdexcept>
#include <string>
#include <thread>
#include <vector>

#include "policies/smolvla/train_batch.h"

using namespace guard::smolvla;

namespace {

// Five units of different sizes through one small layer; the loss couples them (a norm over
// the pooled rows per column), so d loss / d out_u depends on every unit.
struct Toy {
  torch::Tensor w, b, unused;
  std::vector<torch::Tensor> xs;
  Toy() {
    auto g = at::detail::createCPUGenerator(11);
    w = torch::randn({3, 4}, g).requires_grad_(true);
    b = torch::randn({3}, g).requires_grad_(true);
    unused = torch::randn({2}, g).requires_grad_(true);
    for (std::int64_t n : {2, 5, 1, 3, 4}) xs.push_back(torch::randn({n, 4}, g));
  }
  torch::Tensor forward(std::size_t u) const { return torch::tanh(torch::matmul(xs[u], w.t()) + b); }
  static torch::Tensor combine(const std::vector<torch::Tensor>& outs) {
    return torch::cat(outs).pow(2).sum(0).add(0.5).sqrt().sum() + torch::cat(outs).mean().pow(3);
  }
};

}  // namespace

TEST(TrainUnits, UnitGradientsEqualOneBackwardThroughTheWholeGraph) {
  Toy toy;
  // reference: one graph, one backward
  std::vector<torch::Tensor> outs;
  for (std::size_t u = 0; u < toy.xs.size(); ++u) outs.push_back(toy.forward(u));
  const auto ref_loss = Toy::combine(outs);
  const auto ref = torch::autograd::grad({ref_loss}, {toy.w, toy.b});

  std::vector<torch::Tensor> first;
  for (int threads : {1, 2, 3, 8}) {
    const auto unit_outs = run_units(toy.xs.size(), threads, [&](std::size_t u) { return toy.forward(u); });
    ASSERT_EQ(unit_outs.size(), toy.xs.size());
    for (std::size_t u = 0; u < unit_outs.size(); ++u) EXPECT_TRUE(torch::equal(unit_outs[u], outs[u].detach())) << u;
    const auto g = unit_gradients(unit_outs, Toy::combine, {toy.w, toy.b, toy.unused}, threads);
    EXPECT_FLOAT_EQ(g.loss.item<float>(), ref_loss.item<float>()) << threads;
    EXPECT_FALSE(g.loss.requires_grad());
    ASSERT_EQ(g.grads.size(), 3u);
    for (int i = 0; i < 2; ++i) {
      ASSERT_TRUE(g.grads[i].defined());
      EXPECT_TRUE(torch::allclose(g.grads[i], ref[i], 1e-5, 1e-6)) << threads << " " << i << "\n"
                                                                   << g.grads[i] << "\n" << ref[i];
    }
    EXPECT_FALSE(g.grads[2].defined()) << "a parameter no unit reaches has no gradient";
    EXPECT_FALSE(toy.w.grad().defined()) << "nothing is accumulated into .grad";
    // any worker count: the same bits (each unit's backward is the same computation, the sums
    // run in unit order)
    if (first.empty()) {
      first = {g.grads[0], g.grads[1]};
    } else {
      EXPECT_TRUE(torch::equal(g.grads[0], first[0])) << threads;
      EXPECT_TRUE(torch::equal(g.grads[1], first[1])) << threads;
    }
  }
}

TEST(TrainUnits, WorkersKeepTheCallersGradModeAndReportTheirErrors) {
  Toy toy;
  {
    torch::NoGradGuard ng;
    const auto outs = run_units(toy.xs.size(), 2, [&](std::size_t u) { return toy.forward(u); });
    for (const auto& o : outs) EXPECT_FALSE(o.requires_grad());
  }
  // the workers run one libtorch thread each; the caller keeps its own count
  const int before = at::get_num_threads();
  at::set_num_threads(2);
  const auto outs = run_units(toy.xs.size(), 2, [&](std::size_t u) { return toy.forward(u); });
  EXPECT_EQ(at::get_num_threads(), 2);
  int in_new_thread = 0;  // a thread started later takes libtorch's process-wide count
  std::thread([&] { in_new_thread = at::get_num_threads(); }).join();
  EXPECT_EQ(in_new_thread, 2);
  at::set_num_threads(before);
  for (const auto& o : outs) EXPECT_TRUE(o.requires_grad());
  for (int threads : {1, 2}) {
    try {
      run_units(toy.xs.size(), threads, [&](std::size_t u) {
        if (u == 3) throw std::runtime_error("unit 3 failed");
        return toy.forward(u);
      });
      ADD_FAILURE() << "expected the worker's error";
    } catch (const std::runtime_error& e) {
      EXPECT_EQ(std::string(e.what()), "unit 3 failed");
    }
  }
  EXPECT_THROW(run_units(2, 0, [&](std::size_t u) { return toy.forward(u); }), std::invalid_argument);
  EXPECT_TRUE(run_units(0, 2, [&](std::size_t u) { return toy.forward(u); }).empty());
}
