// Tests of the data-parallel step (train_batch.h: run_units, unit_gradients): per-unit
// backward passes on worker threads against one backward through the whole graph (the second
// code path), bit-identical results for any worker count, unreached parameters, grad mode and
// errors in a worker.
#include <gtest/gtest.h>
#include <ATen/CPUGeneratorImpl.h>
#include <torch/torch.h>

#include <random>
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

// Per-camera shifts (TrainConfig::camera_shift_pixels): on textured frames, a camera with
// shift 0 is the preprocessed frame exactly, a shifted one is that frame moved by whole pixels
// with replicate padding (found by searching all offsets), and equal shifts for every camera
// draw what one shift for all drew (the same generator state gives the same images).
TEST(GroupImages, PerCameraShiftsLeaveAnUnshiftedCameraExact) {
  const std::int64_t T = 3, S = 16, p = 3;
  std::mt19937_64 rng(5);
  std::uniform_int_distribution<int> px(0, 255);
  std::vector<Demo> demos(2);
  for (auto& d : demos) {
    d.instruction = "lift the cube";
    d.steps = T;
    d.height = d.width = S;
    d.state_dim = d.action_dim = 1;
    d.state.assign(T, 0.f);
    d.actions.assign(T, 0.f);
    for (int cam = 0; cam < 2; ++cam) {
      std::vector<std::uint8_t> f(static_cast<std::size_t>(T * S * S * 3));
      for (auto& v : f) v = static_cast<std::uint8_t>(px(rng));
      d.cameras.push_back(std::move(f));
    }
  }
  BatchDraw draw{"lift the cube", {{0, 1}, {1, 2}, {0, 0}}};
  const FramePreprocess prep = [](const at::Tensor& f, std::int64_t) {
    return f.permute({0, 3, 1, 2}).to(torch::kFloat) / 255.0;
  };
  auto unshifted = [&](std::size_t i, int cam) {
    const auto [demo, t0] = draw.samples[i];
    const auto& fr = demos[demo].cameras[static_cast<std::size_t>(cam)];
    auto f = torch::from_blob(const_cast<std::uint8_t*>(fr.data()) + t0 * S * S * 3, {1, S, S, 3}, torch::kUInt8);
    return prep(f, S)[0];
  };
  auto gen_a = at::detail::createCPUGenerator(11);
  const auto imgs = group_images(demos, draw, 2, S, prep, {p, 0}, gen_a);
  ASSERT_EQ(imgs.sizes(), (std::vector<std::int64_t>{3, 2, 3, S, S}));
  int moved = 0;
  for (std::size_t i = 0; i < draw.samples.size(); ++i) {
    EXPECT_TRUE(torch::equal(imgs[static_cast<std::int64_t>(i)][1], unshifted(i, 1))) << "sample " << i;
    // camera 0: some offset (dy, dx) in [-p, p]^2 of the replicate-padded frame gives it exactly
    const auto padded = torch::nn::functional::pad(unshifted(i, 0).unsqueeze(0),
                                                   torch::nn::functional::PadFuncOptions({p, p, p, p}).mode(torch::kReplicate))[0];
    bool found = false, at_zero = false;
    for (std::int64_t oy = 0; oy <= 2 * p; ++oy)
      for (std::int64_t ox = 0; ox <= 2 * p; ++ox)
        if (torch::equal(padded.narrow(1, oy, S).narrow(2, ox, S), imgs[static_cast<std::int64_t>(i)][0])) {
          found = true;
          at_zero = at_zero || (oy == p && ox == p);
        }
    EXPECT_TRUE(found) << "sample " << i;
    moved += at_zero ? 0 : 1;
  }
  EXPECT_GT(moved, 0);  // P(all three at the centre) = (1/49)^3 for a working draw

  // equal per-camera shifts = the old single shift: two offsets per camera, samples then cameras
  auto gen_b = at::detail::createCPUGenerator(11);
  auto gen_c = at::detail::createCPUGenerator(11);
  const auto both = group_images(demos, draw, 2, S, prep, {p, p}, gen_b);
  std::vector<at::Tensor> by_hand;
  for (std::size_t i = 0; i < draw.samples.size(); ++i)
    for (int cam = 0; cam < 2; ++cam) {
      const auto padded = torch::nn::functional::pad(unshifted(i, cam).unsqueeze(0),
                                                     torch::nn::functional::PadFuncOptions({p, p, p, p}).mode(torch::kReplicate));
      auto off = torch::randint(2 * p + 1, {2}, gen_c, torch::kLong);
      by_hand.push_back(padded.narrow(2, off[0].item<std::int64_t>(), S).narrow(3, off[1].item<std::int64_t>(), S)[0]);
    }
  for (std::size_t k = 0; k < by_hand.size(); ++k)
    EXPECT_TRUE(torch::equal(both[static_cast<std::int64_t>(k / 2)][static_cast<std::int64_t>(k % 2)], by_hand[k])) << k;

  EXPECT_THROW(group_images(demos, draw, 2, S, prep, {p}, gen_a), std::invalid_argument);
}

TEST(GroupImages, CameraShiftsResolveAndRefuseWithOneLine) {
  EXPECT_EQ(camera_shifts(4, {}, 2), (std::vector<std::int64_t>{4, 4}));
  EXPECT_EQ(camera_shifts(4, {4, 0}, 2), (std::vector<std::int64_t>{4, 0}));
  try {
    camera_shifts(4, {4, 0, 1}, 2);
    ADD_FAILURE() << "expected an error";
  } catch (const std::invalid_argument& e) {
    EXPECT_EQ(std::string(e.what()),
              "camera_shift_pixels: 3 values for a policy with 2 cameras (expected one per camera, in its camera order)");
  }
  EXPECT_THROW(camera_shifts(4, {-1, 0}, 2), std::invalid_argument);
  TrainConfig t;
  t.camera_shift_pixels = {2, -1};
  ASSERT_EQ(t.problems().size(), 1u);
  EXPECT_EQ(t.problems()[0], "train config: camera_shift_pixels must be >= 0, got -1");
}
