// Tests of SmolVLA training: the schedule's closed form, HDF5 demo loading,
// loss going down on a tiny synthetic task, determinism, exact resume, and a
// trained checkpoint loading back through load_smolvla.
#include <gtest/gtest.h>
#include <nlohmann/json.hpp>
#include <torch/torch.h>

#include <cmath>
#include <filesystem>
#include <fstream>
#include <random>
#include <map>
#include <set>

#include "guard/io/hdf5.h"
#include "guard/policies/smolvla/checkpoint.h"
#include "guard/policies/smolvla/preprocess.h"
#include "guard/policies/smolvla/train.h"
#include "guard_test_config.h"
#include "policies/smolvla/train_batch.h"
#include "policies/train_fixtures.h"

using namespace guard::smolvla;
using guard::testing::write_demo_file;
const auto quick = guard::testing::quick_train_config;
namespace fs = std::filesystem;

namespace {

std::string tmp_dir(const std::string& name) {
  auto p = fs::path(GUARD_BINARY_DIR) / "test_tmp" / name;
  fs::remove_all(p);
  fs::create_directories(p);
  return p.string();
}

// Two tasks; the action is a fixed linear function of the state, the frames a
// brightness that encodes the state's first entry.
std::vector<Demo> synthetic_demos(int n, int T, std::uint64_t seed) {
  std::mt19937_64 rng(seed);
  std::normal_distribution<float> g(0.f, 1.f);
  std::vector<Demo> out;
  for (int i = 0; i < n; ++i) {
    Demo d;
    d.instruction = i % 2 ? "push the red block" : "lift the cube";
    d.steps = T;
    d.height = d.width = 16;
    d.state_dim = 5;
    d.action_dim = 4;
    d.cameras.assign(2, std::vector<std::uint8_t>(T * 16 * 16 * 3));
    for (int t = 0; t < T; ++t) {
      float s[5];
      for (float& x : s) x = g(rng);
      for (int k = 0; k < 5; ++k) d.state.push_back(s[k]);
      const float sign = i % 2 ? -1.f : 1.f;
      for (int k = 0; k < 4; ++k) d.actions.push_back(sign * (0.5f * s[k] - 0.3f * s[k + 1]));
      for (int cam = 0; cam < 2; ++cam)
        std::fill_n(d.cameras[cam].begin() + t * 16 * 16 * 3, 16 * 16 * 3,
                    static_cast<std::uint8_t>(std::clamp(128.f + 40.f * s[0], 0.f, 255.f)));
    }
    out.push_back(std::move(d));
  }
  return out;
}

struct TrainSetup {
  std::vector<Demo> demos = synthetic_demos(6, 12, 1);
  Tokenizer tok = Tokenizer::build_word_level({"push the red block", "lift the cube"});
  std::unique_ptr<SmolVLA> policy;
  explicit TrainSetup(std::uint64_t seed) {
    auto c = training_config("tiny", demos, tok.vocab_size());
    policy = std::make_unique<SmolVLA>(c, seed);
    policy->normalizer() = fit_normalizer(demos, c);
  }
};

// Random prefix inputs of batch B sharing one instruction: images in [-1, 1], then the
// state, both drawn from g in that order.
PrefixInputs random_prefix_inputs(const SmolVLAConfig& c, const Tokenizer& tok, const std::string& instruction,
                                  std::int64_t B, at::Generator& g) {
  const auto S = c.prefix.vision.image_size;
  PrefixInputs in;
  in.images = torch::rand({B, c.prefix.n_cameras, 3, S, S}, g) * 2 - 1;
  auto lang = language_tensors(tok.encode_task(instruction, c.tokenizer_max_length), B);
  in.tokens = lang.tokens;
  in.token_mask = lang.mask;
  in.state = torch::randn({B, c.prefix.max_state_dim}, g);
  return in;
}

// A tiny-config job on two synthetic demos (8 steps, 5-dim state, n_cameras cameras) written to
// dir/demos.h5, training `steps` quick steps into dir/run.
TrainJob tiny_job(const std::string& dir, int n_cameras, std::int64_t steps) {
  const std::string path = dir + "/demos.h5";
  write_demo_file(path, synthetic_demos(2, 8, 5), n_cameras);
  TrainJob job;
  job.demos_path = path;
  job.out_dir = dir + "/run";
  job.config_name = "tiny";
  job.train = quick(steps);
  return job;
}

}  // namespace

TEST(SmolvlaTrain, WarmupCosineScheduleClosedForm) {
  TrainConfig t;
  t.steps = 100;
  t.lr = 1e-3;
  t.warmup_steps = 10;
  t.decay_lr = 1e-5;
  EXPECT_DOUBLE_EQ(t.lr_at(0), 1e-3 / 11);
  EXPECT_NEAR(t.lr_at(5), 1e-3 * (1.0 / 11 + (10.0 / 11) * 0.5), 1e-15);
  EXPECT_DOUBLE_EQ(t.lr_at(10), 1e-5 + (1e-3 - 1e-5) * 0.5 * (1 + std::cos(M_PI * 0.1)));
  EXPECT_NEAR(t.lr_at(100), 1e-5, 1e-15);
  EXPECT_NEAR(t.lr_at(1000), 1e-5, 1e-15);
  t.batch_size = 0;
  EXPECT_EQ(t.problems().size(), 1u);
}

TEST(SmolvlaTrain, LoadsDemosFromHdf5) {
  const auto dir = tmp_dir("train_hdf5");
  const std::string path = dir + "/demos.h5";
  {
    auto f = guard::io::Hdf5File::open(path, guard::io::FileMode::kCreate);
    for (int i = 0; i < 2; ++i) {
      auto g = f.create_group("data/demo_" + std::to_string(i));
      g.set_attr("instruction", i ? "b task" : "a task");
      std::vector<std::uint8_t> img(3 * 8 * 8 * 3, static_cast<std::uint8_t>(10 * i));
      g.write("obs/agentview_rgb", img, {3, 8, 8, 3});
      g.write("obs/eye_in_hand_rgb", img, {3, 8, 8, 3});
      g.write("obs/robot_state", std::vector<float>(3 * 8, 0.5f * i), {3, 8});
      g.write("actions", std::vector<float>(3 * 4, 0.25f), {3, 4});
      g.write("dones", std::vector<std::int64_t>{0, 0, 1}, {3});
      if (i == 0) g.mark_complete();  // demo_1 lacks the marker only if "complete" is set to 0
    }
    f.close();
  }
  auto demos = load_demos(path);
  ASSERT_EQ(demos.size(), 2u);
  EXPECT_EQ(demos[1].instruction, "b task");
  EXPECT_EQ(demos[1].cameras.size(), 2u);
  EXPECT_EQ(demos[1].height, 8);
  EXPECT_EQ(demos[1].state_dim, 8);
  EXPECT_EQ(demos[1].state[3], 0.5f);
  EXPECT_EQ(demos[0].action_dim, 4);
  EXPECT_THROW(load_demos(dir + "/missing.h5"), std::exception);
  // a demo a killed writer left (marker present and 0) is an error naming it, not a demo
  // silently left out of training
  {
    auto f = guard::io::Hdf5File::open(path, guard::io::FileMode::kReadWrite);
    f.open_group("data/demo_1").set_attr("complete", std::int64_t{0});
  }
  try {
    load_demos(path);
    ADD_FAILURE() << "expected an error for the incomplete demo";
  } catch (const std::runtime_error& e) {
    EXPECT_NE(std::string(e.what()).find("data/demo_1: incomplete"), std::string::npos) << e.what();
  }
  // a group name that is not demo_<index> says so instead of std::stol's "stol"
  {
    auto f = guard::io::Hdf5File::open(path, guard::io::FileMode::kReadWrite);
    f.open_group("data/demo_1").set_attr("complete", std::int64_t{1});
    f.create_group("data/demo_x");
  }
  try {
    load_demos(path);
    ADD_FAILURE() << "expected an error for data/demo_x";
  } catch (const std::runtime_error& e) {
    EXPECT_NE(std::string(e.what()).find("data/demo_x: expected a group name demo_<index>"), std::string::npos) << e.what();
  }
}

TEST(SmolvlaTrain, LossGoesDownAndRunsAreDeterministic) {
  TrainSetup a(3);
  Trainer ta(*a.policy, a.tok, a.demos, quick(150));
  // Fixed evaluation batches, before and after.
  auto eval = [&](Trainer& t) {
    double s = 0;
    for (int k = 0; k < 8; ++k) s += t.loss_of_step(100000 + k);
    return s / 8;
  };
  const double before = eval(ta);
  std::vector<double> first3;
  for (int i = 0; i < 150; ++i) {
    auto s = ta.step();
    ASSERT_TRUE(std::isfinite(s.loss));
    if (i < 3) first3.push_back(s.loss);
  }
  const double after = eval(ta);
  EXPECT_LT(after, 0.85 * before) << "before " << before << " after " << after;
  // Same seed, same losses.
  TrainSetup b(3);
  Trainer tb(*b.policy, b.tok, b.demos, quick(150));
  for (int i = 0; i < 3; ++i) EXPECT_EQ(tb.step().loss, first3[i]);
}

TEST(SmolvlaTrain, TasksPerBatchMixesInstructionsAndStillLearns) {
  // One task per batch: a single group of the whole batch; over steps both tasks appear.
  {
    TrainSetup a(5);
    Trainer t(*a.policy, a.tok, a.demos, quick(1));
    std::set<std::string> seen;
    for (int s = 0; s < 20; ++s) {
      const auto groups = t.batch_tasks(s);
      ASSERT_EQ(groups.size(), 1u);
      EXPECT_EQ(groups[0].second, 4);
      seen.insert(groups[0].first);
    }
    EXPECT_EQ(seen.size(), 2u);
  }
  // Two (and "five", clamped to the two tasks there are): both instructions in every batch,
  // the batch split 2 + 2, and training on such batches lowers the loss.
  for (std::int64_t g : {2, 5}) {
    TrainSetup a(5);
    auto cfg = quick(120);
    cfg.tasks_per_batch = g;
    Trainer t(*a.policy, a.tok, a.demos, cfg);
    for (int s = 0; s < 20; ++s) {
      const auto groups = t.batch_tasks(s);
      ASSERT_EQ(groups.size(), 2u);
      EXPECT_NE(groups[0].first, groups[1].first);
      EXPECT_FALSE(groups[0].first.empty());
      EXPECT_EQ(groups[0].second + groups[1].second, 4);
      EXPECT_EQ(groups[0].second, 2);
    }
    if (g != 2) continue;
    auto eval = [&] {
      double s = 0;
      for (int k = 0; k < 8; ++k) s += t.loss_of_step(100000 + k);
      return s / 8;
    };
    const double before = eval();
    EXPECT_EQ(t.loss_of_step(7), t.loss_of_step(7));  // deterministic
    for (int i = 0; i < 120; ++i) ASSERT_TRUE(std::isfinite(t.step().loss));
    EXPECT_LT(eval(), 0.85 * before);
  }
  TrainConfig bad = quick(1);
  bad.tasks_per_batch = 0;
  EXPECT_EQ(bad.problems().size(), 1u);
}

// Keeps the first T frames of a demo.
void truncate(Demo& d, std::int64_t T) {
  d.steps = T;
  d.state.resize(static_cast<std::size_t>(T * d.state_dim));
  d.actions.resize(static_cast<std::size_t>(T * d.action_dim));
  for (auto& cam : d.cameras) cam.resize(static_cast<std::size_t>(T * d.height * d.width * 3));
}

// "demos" draws every task (and every demo of a task) equally often whatever its length;
// "frames" makes every frame equally likely: tasks weighted by their frames, demos within a
// task by their length, start frames uniform within the demo. Statistical check: each rate is
// a binomial proportion over >= 500 draws, asserted within >= 3 standard deviations.
TEST(SmolvlaTrain, FrameSamplingWeighsTasksAndDemosByTheirFrames) {
  auto demos = synthetic_demos(4, 30, 2);  // demos 0, 2: "lift the cube"; 1, 3: "push the red block"
  truncate(demos[0], 6);
  truncate(demos[2], 24);  // lift: 6 + 24 = 30 frames, push: 30 + 30 = 60
  Tokenizer tok = Tokenizer::build_word_level({"push the red block", "lift the cube"});
  auto c = training_config("tiny", demos, tok.vocab_size());
  SmolVLA policy(c, 1);
  policy.normalizer() = fit_normalizer(demos, c);
  struct Rates {
    double push = 0, lift_demo0 = 0, t0_mean_demo2 = 0;
  };
  auto rates = [&](const std::string& sampling) {
    auto cfg = quick(1);
    cfg.sampling = sampling;
    Trainer t(policy, tok, demos, cfg);
    EXPECT_EQ(t.batch_draws(3)[0].samples, t.batch_draws(3)[0].samples);  // deterministic
    int steps = 600, push = 0, lift = 0, demo0 = 0, n2 = 0;
    double t0_sum2 = 0;
    for (int s = 0; s < steps; ++s) {
      const auto draws = t.batch_draws(s);
      EXPECT_EQ(draws.size(), 1u);
      const bool is_push = draws[0].instruction == "push the red block";
      push += is_push;
      for (const auto& [i, t0] : draws[0].samples) {
        EXPECT_EQ(demos[i].instruction, draws[0].instruction);
        EXPECT_GE(t0, 0);
        EXPECT_LT(t0, demos[i].steps);
        if (is_push) continue;
        ++lift;
        demo0 += i == 0;
        if (i == 2) ++n2, t0_sum2 += static_cast<double>(t0);
      }
    }
    return Rates{static_cast<double>(push) / steps, static_cast<double>(demo0) / lift, t0_sum2 / std::max(n2, 1)};
  };
  // 600 task draws (sd <= 0.021), >= 700 lift samples (sd <= 0.019), start frames of demo 2
  // uniform on 0..23 (mean 11.5, sd of the mean <= 6.9 / sqrt(280) = 0.41)
  const Rates f = rates("frames");
  EXPECT_NEAR(f.push, 2.0 / 3.0, 0.07);
  EXPECT_NEAR(f.lift_demo0, 0.2, 0.06);
  EXPECT_NEAR(f.t0_mean_demo2, 11.5, 1.5);
  const Rates d = rates("demos");
  EXPECT_NEAR(d.push, 0.5, 0.07);
  EXPECT_NEAR(d.lift_demo0, 0.5, 0.07);
  EXPECT_NEAR(d.t0_mean_demo2, 11.5, 1.5);
  auto bad = quick(1);
  bad.sampling = "episodes";
  ASSERT_EQ(bad.problems().size(), 1u);
  EXPECT_NE(bad.problems()[0].find("sampling"), std::string::npos);
}

// Second code path: M flow samples sharing one encoded prefix give the same error, and the
// same parameter gradients, as encoding the batch tiled M times (every copy its own prefix
// forward) with the same noise and times; the trainer with flow_samples = 1 is unchanged.
TEST(SmolvlaTrain, FlowSamplesShareThePrefixLikeATiledBatch) {
  TrainSetup a(6);
  const auto& c = a.policy->config();
  const std::int64_t B = 3, M = 4, H = c.expert.chunk_size;
  auto g = at::detail::createCPUGenerator(21);
  const PrefixInputs in = random_prefix_inputs(c, a.tok, "lift the cube", B, g);
  auto actions = torch::randn({B, H, c.expert.max_action_dim}, g);
  auto valid = torch::ones({B, H, 1});
  valid[2].narrow(0, H - 3, 3).zero_();  // a chunk cut short by the demo's end

  a.policy->set_trainable(true);
  auto grads = [&] {
    std::vector<torch::Tensor> out;
    for (auto& [name, p] : a.policy->named_parameters()) {
      out.push_back(p.grad().defined() ? p.grad().clone() : torch::zeros_like(p));
      if (p.grad().defined()) p.mutable_grad().zero_();
    }
    return out;
  };
  auto g1 = at::detail::createCPUGenerator(77);
  const auto w = padding_weights(c.action_dim, c.expert.max_action_dim, "balanced");
  auto shared = flow_matching_error(*a.policy, in, actions, valid, M, g1, w);
  (shared.err_sum / shared.valid_sum).backward();
  const auto grad_shared = grads();

  PrefixInputs tiled = in;
  tiled.images = in.images.repeat({M, 1, 1, 1, 1});
  tiled.tokens = in.tokens.repeat({M, 1});
  tiled.token_mask = in.token_mask.repeat({M, 1});
  tiled.state = in.state.repeat({M, 1});
  auto g2 = at::detail::createCPUGenerator(77);
  auto sep = flow_matching_error(*a.policy, tiled, actions.repeat({M, 1, 1}), valid.repeat({M, 1, 1}), 1, g2, w);
  (sep.err_sum / sep.valid_sum).backward();
  const auto grad_sep = grads();

  EXPECT_EQ(shared.valid_sum.item<double>(), static_cast<double>(M * (B * H - 3)));
  EXPECT_EQ(sep.valid_sum.item<double>(), shared.valid_sum.item<double>());
  const double e = shared.err_sum.item<double>();
  EXPECT_GT(e, 0);
  EXPECT_NEAR(sep.err_sum.item<double>(), e, 1e-5 * e);
  ASSERT_EQ(grad_shared.size(), grad_sep.size());
  double diff = 0, norm = 0;
  for (std::size_t i = 0; i < grad_shared.size(); ++i) {
    diff += (grad_shared[i] - grad_sep[i]).pow(2).sum().item<double>();
    norm += grad_sep[i].pow(2).sum().item<double>();
  }
  EXPECT_GT(norm, 0);
  EXPECT_LT(std::sqrt(diff), 1e-4 * std::sqrt(norm));
  // One draw per sample is the trainer's default, and more draws change the step's loss.
  TrainSetup b(6);
  auto one = quick(1), four = quick(1);
  four.flow_samples = 4;
  EXPECT_EQ(one.flow_samples, 1);
  const double l1 = Trainer(*b.policy, b.tok, b.demos, one).loss_of_step(3);
  const double l4 = Trainer(*b.policy, b.tok, b.demos, four).loss_of_step(3);
  EXPECT_TRUE(std::isfinite(l4));
  EXPECT_NE(l1, l4);
  four.flow_samples = 0;
  EXPECT_EQ(four.problems().size(), 1u);
  auto g3 = at::detail::createCPUGenerator(1);
  EXPECT_THROW(flow_matching_error(*a.policy, in, actions, valid, 0, g3, w), std::invalid_argument);
}

TEST(SmolvlaTrain, StateNoisePerturbsOnlyTheState) {
  // Same policy, same step: the batch's frames, actions, flow noise and times are drawn as
  // without state noise (a vanishing std gives the noise-free loss), a real std changes the
  // loss (the noise reaches the state token), and the draw is seeded (twice the same).
  TrainSetup a(4);
  auto clean = quick(1);
  const double l0 = Trainer(*a.policy, a.tok, a.demos, clean).loss_of_step(7);
  auto tiny = clean;
  tiny.state_noise = 1e-6;
  EXPECT_NEAR(Trainer(*a.policy, a.tok, a.demos, tiny).loss_of_step(7), l0, 1e-5 * std::abs(l0));
  auto noisy = clean;
  noisy.state_noise = 2.0;
  Trainer tn(*a.policy, a.tok, a.demos, noisy);
  const double l1 = tn.loss_of_step(7);
  EXPECT_GT(std::abs(l1 - l0), 1e-3 * std::abs(l0));
  EXPECT_EQ(tn.loss_of_step(7), l1);
  for (double bad : {-0.1, std::nan("")}) {
    auto b = clean;
    b.state_noise = bad;
    EXPECT_EQ(b.problems().size(), 1u) << bad;
  }
}

// Per-camera shifts reach the trainer: equal ones are the single shift (same loss, same draws),
// a count other than the policy's cameras is refused before any step.
TEST(SmolvlaTrain, CameraShiftsAreCheckedAgainstThePolicysCameras) {
  TrainSetup a(4);
  auto one = quick(1);
  const double l0 = Trainer(*a.policy, a.tok, a.demos, one).loss_of_step(3);
  auto same = one;
  same.camera_shift_pixels = {one.shift_pixels, one.shift_pixels};
  EXPECT_EQ(Trainer(*a.policy, a.tok, a.demos, same).loss_of_step(3), l0);
  auto wrong = one;
  wrong.camera_shift_pixels = {2};
  EXPECT_THROW(Trainer(*a.policy, a.tok, a.demos, wrong), std::invalid_argument);
}

// LeRobot's switches: "vision" keeps the vision tower bit-exact while the connector, text
// layers, state_proj and expert move; "vlm" keeps vision, connector and text layers and
// moves only state_proj and the expert. Freezing changes no batch (same first loss) and
// the frozen parameters get no gradient.
TEST(SmolvlaTrain, FreezeKeepsThePrefixPartsFixed) {
  const std::string vlm = "model.vlm_with_expert.vlm.model.";
  auto prefix_of = [](const std::string& name, const std::string& p) { return name.compare(0, p.size(), p) == 0; };
  for (const std::string mode : {"vision", "vlm"}) {
    TrainSetup a(4);
    std::map<std::string, torch::Tensor> before;
    for (const auto& kv : a.policy->named_parameters()) before[kv.first] = kv.second.clone();
    auto cfg = quick(3);
    cfg.freeze = mode;
    Trainer t(*a.policy, a.tok, a.demos, cfg);
    TrainSetup b(4);
    EXPECT_EQ(t.loss_of_step(0), Trainer(*b.policy, b.tok, b.demos, quick(3)).loss_of_step(0)) << mode;
    for (int i = 0; i < 3; ++i) t.step();
    int fixed = 0, moved = 0;
    for (const auto& kv : a.policy->named_parameters()) {
      const bool frozen = mode == "vision" ? prefix_of(kv.first, vlm + "vision_model.") : prefix_of(kv.first, vlm);
      EXPECT_EQ(frozen_under(kv.first, mode), frozen) << kv.first;
      const bool same = torch::equal(kv.second, before.at(kv.first));
      if (frozen) {
        EXPECT_TRUE(same) << mode << " " << kv.first;
        EXPECT_FALSE(kv.second.grad().defined()) << mode << " " << kv.first;
        ++fixed;
      } else if (!same) {
        ++moved;
      }
      // the parts that must train under either mode
      if (prefix_of(kv.first, "model.state_proj.") || prefix_of(kv.first, "model.action_out_proj."))
        EXPECT_FALSE(same) << mode << " " << kv.first;
      if (mode == "vision" && prefix_of(kv.first, vlm + "text_model.layers.0.self_attn.q_proj"))
        EXPECT_FALSE(same) << kv.first;
    }
    EXPECT_GT(fixed, 4) << mode;
    EXPECT_GT(moved, 4) << mode;
  }
  // A frozen run's checkpoint holds moments only for what trained: resuming it unfrozen is a
  // one-line error naming the file and --freeze, not a half-restored optimizer.
  {
    const auto dir = tmp_dir("train_freeze_resume");
    TrainSetup a(4);
    auto cfg = quick(2);
    cfg.freeze = "vlm";
    Trainer t(*a.policy, a.tok, a.demos, cfg);
    t.step();
    const auto step_dir = t.save_checkpoint(dir);
    TrainSetup b(4);
    Trainer unfrozen(*b.policy, b.tok, b.demos, quick(2));
    try {
      unfrozen.resume(step_dir);
      ADD_FAILURE() << "expected an error";
    } catch (const std::runtime_error& e) {
      const std::string msg = e.what();
      EXPECT_NE(msg.find("optimizer_state.safetensors: no optimizer state for 'model.vlm_with_expert.vlm."), std::string::npos)
          << msg;
      EXPECT_NE(msg.find("--freeze"), std::string::npos) << msg;
    }
  }
  EXPECT_FALSE(frozen_under("model.vlm_with_expert.vlm.model.text_model.norm.weight", "none"));
  EXPECT_THROW(frozen_under("x", "prefix"), std::invalid_argument);
  auto bad = quick(3);
  bad.freeze = "text";
  ASSERT_EQ(bad.problems().size(), 1u);
  EXPECT_NE(bad.problems()[0].find("freeze"), std::string::npos);
}

// A step's instruction groups run on TrainConfig::threads workers, one libtorch thread each,
// their gradients summed in group order: 1, 2 and 3 workers (more than the batch's two groups)
// take bit-identical steps. The step's loss is loss_of_step's, which runs the groups one after
// the other through one graph (the second code path), and a step moves the parameters as with
// one worker whatever the count.
TEST(SmolvlaTrain, WorkerThreadsTakeBitIdenticalSteps) {
  std::vector<double> losses1, norms1;
  std::vector<torch::Tensor> params1;
  for (int threads : {1, 2, 3}) {
    TrainSetup a(6);
    auto cfg = quick(4);
    cfg.tasks_per_batch = 2;
    cfg.threads = threads;
    Trainer t(*a.policy, a.tok, a.demos, cfg);
    ASSERT_EQ(t.batch_tasks(0).size(), 2u);
    std::vector<double> losses, norms;
    for (int i = 0; i < 4; ++i) {
      const double serial = t.loss_of_step(i);
      const auto s = t.step();
      EXPECT_NEAR(s.loss, serial, 1e-6 * std::abs(serial)) << "threads " << threads << " step " << i;
      losses.push_back(s.loss);
      norms.push_back(s.grad_norm);
    }
    std::vector<torch::Tensor> params;
    for (const auto& kv : a.policy->named_parameters()) params.push_back(kv.second.detach().clone());
    if (threads == 1) {
      losses1 = losses, norms1 = norms, params1 = params;
      continue;
    }
    EXPECT_EQ(losses, losses1) << "threads " << threads;
    EXPECT_EQ(norms, norms1) << "threads " << threads;
    ASSERT_EQ(params.size(), params1.size());
    for (std::size_t i = 0; i < params.size(); ++i) EXPECT_TRUE(torch::equal(params[i], params1[i])) << threads << " " << i;
  }
  auto bad = quick(1);
  bad.threads = 0;
  ASSERT_EQ(bad.problems().size(), 1u);
  EXPECT_NE(bad.problems()[0].find("threads"), std::string::npos);
}

TEST(SmolvlaTrain, ResumeContinuesExactly) {
  const auto dir = tmp_dir("train_resume");
  TrainSetup a(4);
  Trainer ta(*a.policy, a.tok, a.demos, quick(6));
  for (int i = 0; i < 6; ++i) ta.step();
  TrainSetup b(4);
  Trainer tb(*b.policy, b.tok, b.demos, quick(6));
  for (int i = 0; i < 3; ++i) tb.step();
  const auto step_dir = tb.save_checkpoint(dir);
  EXPECT_TRUE(fs::exists(fs::path(dir) / "checkpoints" / "last" / "pretrained_model" / "model.safetensors"));
  TrainSetup c(99);  // different init: everything must come from the checkpoint
  Trainer tc(*c.policy, c.tok, c.demos, quick(6));
  tc.resume(step_dir);
  EXPECT_EQ(tc.steps_done(), 3);
  for (int i = 0; i < 3; ++i) tc.step();
  auto pa = a.policy->named_parameters(), pc = c.policy->named_parameters();
  for (std::size_t i = 0; i < pa.size(); ++i) EXPECT_TRUE(torch::equal(pa[i].second, pc[i].second)) << pa[i].first;
  // The saved model loads through the checkpoint loader, tokenizer included.
  auto loaded = load_smolvla(step_dir + "/pretrained_model");
  EXPECT_EQ(loaded->config().state_dim, 5);
  auto tok = Tokenizer::from_file(step_dir + "/pretrained_model/tokenizer.json");
  EXPECT_EQ(tok.encode_task("lift the cube", 8).ids, a.tok.encode_task("lift the cube", 8).ids);
}

TEST(SmolvlaTrain, TrainJobWritesLogCheckpointsAndResumes) {
  const auto dir = tmp_dir("train_job");
  TrainJob job = tiny_job(dir, 2, 4);
  job.train.log_every = 2;
  job.train.sampling = "frames";  // a non-default value, to see it recorded
  std::int64_t calls = 0;
  auto last = run_train_job(job, [&](std::int64_t, std::int64_t, double) { ++calls; });
  EXPECT_EQ(last.step, 4);
  EXPECT_EQ(calls, 4);
  std::ifstream log(job.out_dir + "/loss.jsonl");
  int lines = 0;
  for (std::string line; std::getline(log, line);) ++lines;
  EXPECT_EQ(lines, 2);
  EXPECT_TRUE(fs::exists(job.out_dir + "/checkpoints/last/pretrained_model/config.json"));
  // Every checkpoint says how it was made (LeRobot's train_config.json fields).
  const auto read_config = [&] {
    std::ifstream in(job.out_dir + "/checkpoints/last/pretrained_model/train_config.json");
    return nlohmann::json::parse(in);
  };
  {
    const auto c = read_config();
    EXPECT_EQ(c.at("steps").get<std::int64_t>(), 4);
    EXPECT_EQ(c.at("batch_size").get<std::int64_t>(), job.train.batch_size);
    EXPECT_EQ(c.at("seed").get<std::uint64_t>(), job.train.seed);
    EXPECT_EQ(c.at("log_freq").get<std::int64_t>(), 2);
    EXPECT_EQ(c.at("dataset").at("demos").get<std::string>(), job.demos_path);
    EXPECT_EQ(c.at("policy").at("config").get<std::string>(), job.config_name);
    EXPECT_DOUBLE_EQ(c.at("optimizer").at("lr").get<double>(), job.train.lr);
    EXPECT_DOUBLE_EQ(c.at("optimizer").at("betas").at(1).get<double>(), job.train.beta2);
    EXPECT_EQ(c.at("scheduler").at("num_warmup_steps").get<std::int64_t>(), job.train.warmup_steps);
    EXPECT_EQ(c.at("scheduler").at("num_decay_steps").get<std::int64_t>(), 4);  // decay_steps 0: = steps
    EXPECT_EQ(c.at("augmentation").at("shift_pixels").get<std::int64_t>(), job.train.shift_pixels);
    EXPECT_TRUE(c.at("augmentation").at("camera_shift_pixels").empty());  // --shift for every camera
    EXPECT_EQ(c.at("sampling").get<std::string>(), job.train.sampling);
    EXPECT_FALSE(c.at("resume").get<bool>());
  }
  // Resume to 6 steps: same result as 6 straight steps.
  job.resume = true;
  job.train.steps = 6;
  auto resumed = run_train_job(job);
  TrainJob straight = job;
  straight.out_dir = dir + "/straight";
  straight.resume = false;
  auto direct = run_train_job(straight);
  EXPECT_EQ(resumed.step, 6);
  EXPECT_EQ(resumed.loss, direct.loss);
  const auto c = read_config();  // the resumed run's newest checkpoint records the resumed job
  EXPECT_EQ(c.at("steps").get<std::int64_t>(), 6);
  EXPECT_TRUE(c.at("resume").get<bool>());
  // the state the policy sees (the synthetic demos' 5 components; the job said 0 = all)
  EXPECT_EQ(c.at("dataset").at("state_dims").get<std::int64_t>(), 5);
  // Resuming the finished run runs no step and reports its last logged one.
  const auto again = run_train_job(job);
  EXPECT_EQ(again.step, 6);
  EXPECT_EQ(again.loss, resumed.loss);
  EXPECT_EQ(again.lr, resumed.lr);
}

// A run killed after its step-2 checkpoint but after logging step 3: resuming drops the
// repeated line, so the log has every step once, in order, with a clock that keeps running.
TEST(SmolvlaTrain, ResumedLossLogHasEveryStepOnceAndAContinuingClock) {
  const auto dir = tmp_dir("train_log_resume");
  TrainJob job = tiny_job(dir, 1, 3);
  job.train.log_every = 1;
  job.train.save_every = 2;
  run_train_job(job);
  // The kill: "last" still points at step 2, the log already has step 3 and a torn line.
  const fs::path last = fs::path(job.out_dir) / "checkpoints" / "last";
  const std::string step2 = fs::path(fs::canonical(last)).parent_path() / "000002";
  ASSERT_TRUE(fs::exists(step2)) << step2;
  fs::remove(last);
  fs::create_directory_symlink("000002", last);
  auto read_log = [&] {
    std::vector<std::pair<std::int64_t, double>> rows;
    std::ifstream in(job.out_dir + "/loss.jsonl");
    for (std::string line; std::getline(in, line);) {
      const auto r = nlohmann::json::parse(line);
      rows.emplace_back(r["step"].get<std::int64_t>(), r["seconds"].get<double>());
    }
    return rows;
  };
  const double seconds_at_2 = read_log()[1].second;
  { std::ofstream(job.out_dir + "/loss.jsonl", std::ios::app) << "{\"step\": 4, \"lo"; }
  EXPECT_DOUBLE_EQ(trim_loss_log(job.out_dir + "/loss.jsonl", 2), seconds_at_2);
  EXPECT_EQ(read_log().size(), 2u);  // the torn line and step 3 are gone
  EXPECT_EQ(trim_loss_log(dir + "/none.jsonl", 2), 0.0);
  job.resume = true;
  job.train.steps = 5;
  run_train_job(job);
  const auto rows = read_log();
  ASSERT_EQ(rows.size(), 5u);
  for (std::size_t i = 0; i < rows.size(); ++i) {
    EXPECT_EQ(rows[i].first, static_cast<std::int64_t>(i + 1));
    if (i > 0) EXPECT_GE(rows[i].second, rows[i - 1].second) << i;
  }
  EXPECT_GE(rows[2].second, seconds_at_2);
}

TEST(SmolvlaTrain, KeepStateDimsKeepsTheLeadingComponents) {
  auto demos = synthetic_demos(2, 3, 7);
  const auto before = demos;
  keep_state_dims(demos, 2);
  for (std::size_t i = 0; i < demos.size(); ++i) {
    ASSERT_EQ(demos[i].state_dim, 2);
    ASSERT_EQ(demos[i].state.size(), 3u * 2u);
    for (int t = 0; t < 3; ++t)
      for (int k = 0; k < 2; ++k) EXPECT_EQ(demos[i].state[t * 2 + k], before[i].state[t * 5 + k]) << t << " " << k;
    EXPECT_EQ(demos[i].actions, before[i].actions);
  }
  keep_state_dims(demos, 2);  // already that size: unchanged
  EXPECT_EQ(demos[0].state.size(), 6u);
  EXPECT_THROW(keep_state_dims(demos, 3), std::invalid_argument);
  EXPECT_THROW(keep_state_dims(demos, 0), std::invalid_argument);
}

TEST(SmolvlaTrain, VisionOverridesResizeTheTower) {
  const auto demos = synthetic_demos(2, 3, 7);
  const auto base = training_config("tiny", demos, 10);  // frames resized to 32: 4x4 patches of 8
  EXPECT_EQ(base.prefix.vision.tokens_per_camera(), 4);   // pixel shuffle 2
  VisionSize v;
  v.width = 96;
  v.n_layers = 3;
  v.scale_factor = 1;
  const auto c = training_config("tiny", demos, 10, v);
  EXPECT_EQ(c.prefix.vision.width, 96);
  EXPECT_EQ(c.prefix.vision.mlp_dim, 192);
  EXPECT_EQ(c.prefix.vision.n_heads, 3);
  EXPECT_EQ(c.prefix.vision.n_layers, 3);
  EXPECT_EQ(c.prefix.vision.tokens_per_camera(), 16);  // one per patch
  EXPECT_EQ(c.prefix.text.width, base.prefix.text.width);
  SmolVLA built(c, 1);  // the overridden config builds and survives a save / load
  built.normalizer() = fit_normalizer(demos, c);
  const auto dir = tmp_dir("vision_overrides");
  save_smolvla(built, dir);
  const auto back = load_smolvla(dir);
  EXPECT_EQ(back->config().prefix.vision.width, 96);
  EXPECT_EQ(back->config().prefix.vision.n_heads, 3);
  EXPECT_EQ(back->config().prefix.vision.n_layers, 3);
  EXPECT_EQ(back->config().prefix.vision.scale_factor, 1);
  EXPECT_EQ(back->config().prefix.vision.mlp_dim, 192);
  VisionSize odd;
  odd.scale_factor = 3;  // does not divide 4 patches per side
  EXPECT_THROW(training_config("tiny", demos, 10, odd), std::invalid_argument);
}

TEST(SmolvlaTrain, TextOverridesResizeTheVlmAndTheExpertTogether) {
  const auto demos = synthetic_demos(2, 3, 7);
  const auto tok = Tokenizer::build_word_level({"lift the cube"});
  TextSize t;
  t.width = 128;
  t.n_layers = 3;
  const auto c = training_config("tiny", demos, tok.vocab_size(), {}, t);
  EXPECT_EQ(c.prefix.text.width, 128);
  EXPECT_EQ(c.prefix.text.mlp_dim, 256);
  EXPECT_EQ(c.prefix.text.n_heads, 4);
  EXPECT_EQ(c.prefix.text.n_kv_heads, 2);
  EXPECT_EQ(c.prefix.text.n_layers, 3);
  EXPECT_EQ(c.expert.width, 96);  // SmolVLA's 0.75 x
  EXPECT_EQ(c.expert.mlp_dim, 192);
  EXPECT_EQ(c.expert.n_heads, 4);
  EXPECT_EQ(c.expert.n_kv_heads, 2);
  EXPECT_EQ(c.expert.n_layers, 3);
  SmolVLA built(c, 1);
  built.normalizer() = fit_normalizer(demos, c);
  // The resized policy trains: a finite flow-matching error whose gradient reaches the text layers.
  const std::int64_t B = 2, H = c.expert.chunk_size;
  auto g = at::detail::createCPUGenerator(5);
  const PrefixInputs in = random_prefix_inputs(c, tok, "lift the cube", B, g);
  built.set_trainable(true);
  const auto err = flow_matching_error(built, in, torch::randn({B, H, c.expert.max_action_dim}, g),
                                       torch::ones({B, H, 1}), 1, g,
                                       padding_weights(c.action_dim, c.expert.max_action_dim, "all"));
  EXPECT_EQ(err.valid_sum.item<double>(), static_cast<double>(B * H));
  const double e = err.err_sum.item<double>();
  EXPECT_TRUE(std::isfinite(e));
  EXPECT_GT(e, 0);
  (err.err_sum / err.valid_sum).backward();
  int text_grads = 0;
  for (auto& [name, p] : built.named_parameters())
    if (name.find("text_model.layers.2.") != std::string::npos && p.grad().defined() && p.grad().abs().sum().item<double>() > 0)
      ++text_grads;
  EXPECT_GT(text_grads, 0);
  // and survives a save / load with its sizes
  const auto dir = tmp_dir("text_overrides");
  save_smolvla(built, dir);
  const auto back = load_smolvla(dir);
  EXPECT_EQ(back->config().prefix.text.width, 128);
  EXPECT_EQ(back->config().prefix.text.n_heads, 4);
  EXPECT_EQ(back->config().prefix.text.n_kv_heads, 2);
  EXPECT_EQ(back->config().prefix.text.n_layers, 3);
  EXPECT_EQ(back->config().expert.width, 96);
  EXPECT_EQ(back->config().expert.n_layers, 3);
  TextSize odd;
  odd.width = 96;  // 3 query heads cannot share KV heads two by two
  EXPECT_THROW(training_config("tiny", demos, tok.vocab_size(), {}, odd), std::invalid_argument);
}

TEST(SmolvlaTrain, TrainJobWithFewerStateDimsSavesThemAndResumes) {
  const auto dir = tmp_dir("train_job_state");
  TrainJob job = tiny_job(dir, 1, 2);  // the agentview camera only
  job.state_dims = 3;
  run_train_job(job);
  auto loaded = load_smolvla(job.out_dir + "/checkpoints/last/pretrained_model");
  EXPECT_EQ(loaded->config().state_dim, 3);
  // Resuming takes the state size from the checkpoint, even without state_dims.
  job.resume = true;
  job.state_dims = 0;
  job.train.steps = 3;
  EXPECT_EQ(run_train_job(job).step, 3);
  job.resume = false;
  job.state_dims = 6;  // more than the file has
  job.out_dir = dir + "/bad";
  EXPECT_THROW(run_train_job(job), std::invalid_argument);
}

// The padding modes weigh the per-dimension squared errors as documented: "none" equals the
// real dims' mean alone, "balanced" that plus the padding's mean, "all" the mean over every dim;
// with the same noise and times the three errors are these closed forms of one residual.
TEST(SmolvlaTrain, PaddingLossWeightsTheDimensions) {
  const auto n = padding_weights(4, 32, "none"), b = padding_weights(4, 32, "balanced"), a = padding_weights(4, 32, "all");
  EXPECT_DOUBLE_EQ(n.sum().item<double>(), 1.0);
  EXPECT_DOUBLE_EQ(n.narrow(0, 4, 28).abs().sum().item<double>(), 0.0);
  EXPECT_NEAR(b.sum().item<double>(), 2.0, 1e-6);
  EXPECT_NEAR(b[10].item<double>(), 1.0 / 28, 1e-7);  // float32
  EXPECT_NEAR(a.sum().item<double>(), 1.0, 1e-6);
  EXPECT_THROW(padding_weights(4, 32, "some"), std::invalid_argument);
  EXPECT_THROW(padding_weights(33, 32, "all"), std::invalid_argument);
  TrainSetup s(6);
  const auto& c = s.policy->config();
  const std::int64_t B = 2, H = c.expert.chunk_size, A = c.expert.max_action_dim, k = c.action_dim;
  auto g = at::detail::createCPUGenerator(31);
  const PrefixInputs in = random_prefix_inputs(c, s.tok, "lift the cube", B, g);
  auto actions = torch::zeros({B, H, A});
  actions.narrow(2, 0, k).copy_(torch::randn({B, H, k}, g));
  auto valid = torch::ones({B, H, 1});
  // per-dimension squared errors from one-hot weights, all with the same generator seed
  std::vector<double> per_dim(static_cast<std::size_t>(A));
  for (std::int64_t d = 0; d < A; ++d) {
    auto gd = at::detail::createCPUGenerator(99);
    auto oh = torch::zeros({A});
    oh[d] = 1.0;
    per_dim[static_cast<std::size_t>(d)] = flow_matching_error(*s.policy, in, actions, valid, 1, gd, oh).err_sum.item<double>();
  }
  double real = 0, pad = 0;
  for (std::int64_t d = 0; d < A; ++d) (d < k ? real : pad) += per_dim[static_cast<std::size_t>(d)];
  EXPECT_GT(pad, 0);  // the padding has an error to train away
  for (const auto& [mode, expect] : {std::pair<const char*, double>{"none", real / k},
                                     {"balanced", real / k + pad / (A - k)},
                                     {"all", (real + pad) / A}}) {
    auto gm = at::detail::createCPUGenerator(99);
    const double e = flow_matching_error(*s.policy, in, actions, valid, 1, gm, padding_weights(k, A, mode)).err_sum.item<double>();
    EXPECT_NEAR(e, expect, 1e-4 * expect) << mode;
  }
  auto bad = quick(1);
  bad.padding_loss = "padded";
  EXPECT_EQ(bad.problems().size(), 1u);
}

// --extra-demos: the extra files join the action training only. The job's policy, tokenizer
// and normaliser are those of --demos alone, and its steps are those of a Trainer built by
// hand on the demos of both files (a second code path: same losses at the logged steps).
TEST(SmolvlaTrain, ExtraDemosJoinTheActionTrainingOnly) {
  const auto dir = tmp_dir("train_extra");
  TrainJob job = tiny_job(dir, 2, 4);
  const std::string extra = dir + "/extra.h5";
  write_demo_file(extra, synthetic_demos(3, 10, 9), 2);  // other states and actions, more frames
  job.extra_demos_paths = {extra};
  run_train_job(job, {});

  // by hand: the fresh-policy path of run_train_job on --demos, then both files' demos
  auto demos = load_demos(job.demos_path);
  std::vector<std::string> texts;
  for (const auto& d : demos) texts.push_back(d.instruction);
  const Tokenizer tok = Tokenizer::build_word_level(texts);
  SmolVLA policy(training_config(job.config_name, demos, tok.vocab_size(), job.vision, job.text), job.train.seed);
  policy.normalizer() = fit_normalizer(demos, policy.config());
  const Normalizer fitted = policy.normalizer();
  for (auto& d : load_demos(extra)) demos.push_back(std::move(d));
  ASSERT_EQ(demos.size(), 5u);
  Trainer trainer(policy, tok, demos, job.train);
  std::map<std::int64_t, double> by_hand;
  for (int s = 0; s < 4; ++s) {
    const TrainStep st = trainer.step();
    by_hand[st.step] = st.loss;
  }
  std::ifstream log(job.out_dir + "/loss.jsonl");
  int compared = 0;
  for (std::string line; std::getline(log, line);) {
    const auto j = nlohmann::json::parse(line);
    const auto step = j.at("step").get<std::int64_t>();
    ASSERT_TRUE(by_hand.count(step)) << step;
    EXPECT_NEAR(j.at("loss").get<double>(), by_hand[step], 1e-6 * (1 + by_hand[step])) << step;
    ++compared;
  }
  EXPECT_GE(compared, 1);  // at least the last step is logged
  {  // and the extra demos made a difference: --demos alone gives another last loss
    auto alone = load_demos(job.demos_path);
    SmolVLA p2(training_config(job.config_name, alone, tok.vocab_size(), job.vision, job.text), job.train.seed);
    p2.normalizer() = fitted;
    Trainer t2(p2, tok, alone, job.train);
    TrainStep last;
    for (int s = 0; s < 4; ++s) last = t2.step();
    EXPECT_GT(std::abs(last.loss - by_hand[4]), 1e-4 * (1 + by_hand[4]));
  }
  // the saved normaliser is the one fitted on --demos alone, not on both files
  auto saved = load_smolvla(job.out_dir + "/checkpoints/last/pretrained_model");
  EXPECT_EQ(saved->normalizer().flat(), fitted.flat());
  EXPECT_NE(fit_normalizer(demos, policy.config()).flat(), fitted.flat());  // both files' would differ
  std::ifstream in(job.out_dir + "/checkpoints/last/pretrained_model/train_config.json");
  const auto c = nlohmann::json::parse(in);
  EXPECT_EQ(c.at("dataset").at("extra_demos"), nlohmann::json::array({extra}));
  EXPECT_EQ(c.at("threads").get<int>(), job.train.threads);
}

TEST(SmolvlaTrain, EmaDecayWarmsUpThenHolds) {
  EXPECT_DOUBLE_EQ(OptimizerState::ema_decay_at(0.999, 1), 2.0 / 11.0);
  EXPECT_DOUBLE_EQ(OptimizerState::ema_decay_at(0.999, 90), 91.0 / 100.0);
  EXPECT_DOUBLE_EQ(OptimizerState::ema_decay_at(0.9, 80), 0.9);  // 81 / 90 = 0.9 exactly from n = 80 on
  EXPECT_DOUBLE_EQ(OptimizerState::ema_decay_at(0.9, 5000), 0.9);
  auto cfg = quick(4);
  cfg.ema_decay = 1.0;
  ASSERT_FALSE(cfg.problems().empty());
  EXPECT_EQ(cfg.problems()[0], "train config: ema_decay must be in [0, 1) (0: no moving average), got 1.000000");
  cfg.ema_decay = -0.5;
  EXPECT_FALSE(cfg.problems().empty());
  cfg.ema_decay = 0.99;
  EXPECT_TRUE(cfg.problems().empty());
}

// With ema_decay the optimisation is the same (raw weights bit-identical to a run without it), the
// checkpoint's pretrained_model holds the average computed by hand from the weights after every
// step, training_state/raw_model the raw weights, and a resumed run continues both exactly.
TEST(SmolvlaTrain, EmaCheckpointHoldsTheAverageAndResumesExactly) {
  const auto dir = tmp_dir("train_ema");
  auto cfg = quick(6);
  cfg.ema_decay = 0.6;  // reached at step 12.5: steps 1-6 use the warm-up (1 + n) / (10 + n)
  TrainSetup plain(4);
  Trainer tp(*plain.policy, plain.tok, plain.demos, quick(6));
  TrainSetup a(4);
  Trainer ta(*a.policy, a.tok, a.demos, cfg);
  std::vector<torch::Tensor> avg;
  for (const auto& kv : a.policy->named_parameters()) avg.push_back(kv.second.detach().clone().to(torch::kFloat64));
  for (int n = 1; n <= 6; ++n) {
    tp.step();
    ta.step();
    const double d = std::min(0.6, (1.0 + n) / (10.0 + n));
    auto ps = a.policy->named_parameters();
    for (std::size_t i = 0; i < ps.size(); ++i) avg[i] = d * avg[i] + (1 - d) * ps[i].second.detach().to(torch::kFloat64);
  }
  const auto pp = plain.policy->named_parameters(), pa = a.policy->named_parameters();
  for (std::size_t i = 0; i < pa.size(); ++i) ASSERT_TRUE(torch::equal(pp[i].second, pa[i].second)) << pa[i].first;
  const auto step_dir = fs::path(ta.save_checkpoint(dir + "/a"));
  // saving left the live weights raw
  for (std::size_t i = 0; i < pa.size(); ++i) ASSERT_TRUE(torch::equal(pp[i].second, pa[i].second)) << pa[i].first;
  auto averaged = load_smolvla((step_dir / "pretrained_model").string());
  auto raw = load_smolvla((step_dir / "training_state" / "raw_model").string());
  const auto pv = averaged->named_parameters(), pr = raw->named_parameters();
  double moved = 0;
  for (std::size_t i = 0; i < pa.size(); ++i) {
    EXPECT_TRUE(torch::equal(pr[i].second, pa[i].second)) << pa[i].first;
    EXPECT_TRUE(torch::allclose(pv[i].second.to(torch::kFloat64), avg[i], 1e-5, 1e-6)) << pa[i].first;
    moved = std::max(moved, (pv[i].second - pa[i].second).abs().max().item<double>());
  }
  EXPECT_GT(moved, 1e-4);  // the average is not the raw weights

  // 3 steps, a checkpoint, 3 more from it in a fresh trainer: the same average and raw weights
  TrainSetup b(4);
  Trainer tb(*b.policy, b.tok, b.demos, cfg);
  for (int i = 0; i < 3; ++i) tb.step();
  const auto mid = tb.save_checkpoint(dir + "/b");
  TrainSetup c(99);
  Trainer tc(*c.policy, c.tok, c.demos, cfg);
  tc.resume(mid);
  for (int i = 0; i < 3; ++i) tc.step();
  const auto end = fs::path(tc.save_checkpoint(dir + "/c"));
  auto averaged_c = load_smolvla((end / "pretrained_model").string());
  const auto pc = c.policy->named_parameters(), pvc = averaged_c->named_parameters();
  for (std::size_t i = 0; i < pa.size(); ++i) {
    EXPECT_TRUE(torch::equal(pc[i].second, pa[i].second)) << pa[i].first;
    EXPECT_TRUE(torch::equal(pvc[i].second, pv[i].second)) << pa[i].first;
  }

  // a run's checkpoint resumes only with its own choice
  TrainSetup d(4);
  Trainer without(*d.policy, d.tok, d.demos, quick(6));
  try {
    without.resume(mid);
    ADD_FAILURE() << "resumed an averaged run without ema_decay";
  } catch (const std::invalid_argument& e) {
    EXPECT_NE(std::string(e.what()).find("raw_model/model.safetensors: the run kept a moving average"), std::string::npos)
        << e.what();
  }
  Trainer plain_saver(*d.policy, d.tok, d.demos, quick(6));
  plain_saver.step();
  const auto plain_dir = plain_saver.save_checkpoint(dir + "/plain");
  EXPECT_FALSE(fs::exists(fs::path(plain_dir) / "training_state" / "raw_model"));
  TrainSetup e(4);
  Trainer with(*e.policy, e.tok, e.demos, cfg);
  try {
    with.resume(plain_dir);
    ADD_FAILURE() << "resumed a plain run with ema_decay";
  } catch (const std::invalid_argument& e) {
    EXPECT_NE(std::string(e.what()).find("raw_model/model.safetensors: missing"), std::string::npos) << e.what();
  }
  auto other = cfg;
  other.ema_decay = 0.7;
  TrainSetup f(4);
  Trainer other_decay(*f.policy, f.tok, f.demos, other);
  try {
    other_decay.resume(mid);
    ADD_FAILURE() << "resumed with another decay";
  } catch (const std::invalid_argument& e) {
    EXPECT_NE(std::string(e.what()).find("training_step.json: the run kept a moving average with ema_decay 0.6"),
              std::string::npos)
        << e.what();
  }
  // a plain run saved into a folder an averaged run used leaves no stale raw_model behind
  Trainer plain_again(*d.policy, d.tok, d.demos, quick(6));
  const auto over = fs::path(plain_again.save_checkpoint(dir + "/b"));
  EXPECT_FALSE(fs::exists(over / "training_state" / "raw_model"));
}

// The job records the decay in train_config.json (both model folders) and a resumed averaged job
// ends where an uninterrupted one does.
TEST(SmolvlaTrain, EmaJobRecordsTheDecayAndResumes) {
  const auto dir = tmp_dir("train_ema_job");
  auto job = tiny_job(dir, 2, 4);
  job.train.ema_decay = 0.9;
  const auto straight = run_train_job(job);
  const auto last = fs::path(job.out_dir) / "checkpoints" / "last";
  for (const char* folder : {"pretrained_model", "training_state/raw_model"}) {
    std::ifstream f(last / folder / "train_config.json");
    ASSERT_TRUE(f) << folder;
    EXPECT_DOUBLE_EQ(nlohmann::json::parse(f).at("ema_decay").get<double>(), 0.9) << folder;
  }
  const auto averaged = load_smolvla((last / "pretrained_model").string());
  auto half = job;
  half.out_dir = dir + "/half";
  half.train.steps = 2;
  run_train_job(half);
  half.train.steps = 4;
  half.resume = true;
  const auto resumed = run_train_job(half);
  EXPECT_EQ(resumed.loss, straight.loss);
  const auto again = load_smolvla((fs::path(half.out_dir) / "checkpoints" / "last" / "pretrained_model").string());
  const auto pa = averaged->named_parameters(), pb = again->named_parameters();
  for (std::size_t i = 0; i < pa.size(); ++i) EXPECT_TRUE(torch::equal(pa[i].second, pb[i].second)) << pa[i].first;
  fs::create_directories(dir + "/p");
  const auto plain = tiny_job(dir + "/p", 2, 1);
  run_train_job(plain);
  std::ifstream f(fs::path(plain.out_dir) / "checkpoints" / "last" / "pretrained_model" / "train_config.json");
  EXPECT_FALSE(nlohmann::json::parse(f).contains("ema_decay"));  // a run without one records what it did before
}
