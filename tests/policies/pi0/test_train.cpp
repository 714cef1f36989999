// Pi0 training (pi0/train.h): the loss against a second path through Pi0's public API, learning
// and determinism, the job's folder (load_pi0, the closed-loop policy, its tokenizer), resume,
// and `guard train-policy --arch pi0` on the command line.
#include "guard/policies/pi0/train.h"

#include <gtest/gtest.h>
#include <nlohmann/json.hpp>
#include <torch/torch.h>

#include <ATen/CPUGeneratorImpl.h>

#include <algorithm>
#include <array>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <memory>
#include <random>
#include <set>
#include <string>
#include <vector>

#include "fixtures.h"
#include "guard/io/hdf5.h"
#include "guard/io/safetensors.h"
#include "guard/policies/pi0/checkpoint.h"
#include "guard/policies/pi0/preprocess.h"
#include "guard/policies/tensor_io.h"
#include "guard/rollout/loop_policy_loader.h"
#include "guard/rollout/pi0_loop_policy.h"
#include "policies/train_fixtures.h"

using namespace guard::pi0;
using guard::smolvla::Demo;
using guard::smolvla::TrainConfig;
using guard::testing::write_demo_file;
const auto quick = guard::testing::quick_train_config;
namespace fs = std::filesystem;

namespace {

const std::vector<std::string> kInstructions = {"push the red block", "lift the cube"};

// Two tasks; the action a fixed linear function of the state (sign by task), the frames a
// brightness that encodes the state's first entry (as the SmolVLA trainer's tests).
std::vector<Demo> synthetic_demos(int n, int T, std::uint64_t seed) {
  std::mt19937_64 rng(seed);
  std::normal_distribution<float> g(0.f, 1.f);
  std::vector<Demo> out;
  for (int i = 0; i < n; ++i) {
    Demo d;
    d.instruction = kInstructions[static_cast<std::size_t>(i % 2)];
    d.steps = T;
    d.height = d.width = 16;
    d.state_dim = 5;
    d.action_dim = 4;
    d.cameras.assign(2, std::vector<std::uint8_t>(static_cast<std::size_t>(T) * 16 * 16 * 3));
    for (int t = 0; t < T; ++t) {
      float s[5];
      for (float& x : s) x = g(rng);
      for (int k = 0; k < 5; ++k) d.state.push_back(s[k]);
      const float sign = i % 2 ? -1.f : 1.f;
      for (int k = 0; k < 4; ++k) d.actions.push_back(sign * (0.5f * s[k] - 0.3f * s[k + 1]));
      for (int cam = 0; cam < 2; ++cam)
        std::fill_n(d.cameras[static_cast<std::size_t>(cam)].begin() + t * 16 * 16 * 3, 16 * 16 * 3,
                    static_cast<std::uint8_t>(std::clamp(128.f + 40.f * s[0] + 20.f * cam, 0.f, 255.f)));
    }
    out.push_back(std::move(d));
  }
  return out;
}

// The tokenizer of the two instructions, trained once per test binary.
const std::string& tokenizer_model() {
  static const std::string path = train_instruction_tokenizer(kInstructions, pi0_test::tmp_dir("train_tok"), 40);
  return path;
}

struct TinyRun {
  std::vector<Demo> demos = synthetic_demos(6, 12, 1);
  Pi0Tokenizer tok{tokenizer_model()};
  std::unique_ptr<Pi0> policy;
  explicit TinyRun(std::uint64_t seed) {
    policy = std::make_unique<Pi0>(training_config("tiny", demos, tok), seed);
    policy->normalizer() = fit_normalizer(demos, policy->config());
  }
};

std::map<std::string, at::Tensor> weights_of(const std::string& model_dir) {
  return guard::to_tensors(guard::io::read_safetensors(model_dir + "/model.safetensors"));
}

}  // namespace

TEST(Pi0Train, TokenizerAndConfigFitTheInstructions) {
  TinyRun s(0);
  const auto& c = s.policy->config();
  EXPECT_EQ(c.vocab_size, s.tok.vocab_size());
  EXPECT_EQ(c.n_cameras, 2);
  EXPECT_EQ(c.state_dim, 5);
  EXPECT_EQ(c.action_dim, 4);
  EXPECT_EQ(c.chunk_size, 5);
  std::set<std::vector<std::int64_t>> distinct;
  for (const auto& text : kInstructions) {
    const auto pieces = s.tok.encode_plain(text);
    ASSERT_FALSE(pieces.empty());
    for (auto id : pieces) EXPECT_NE(id, 1) << "unknown piece in '" << text << "'";  // unk_id 1
    const auto t = s.tok.encode(text, c.tokenizer_max_length);
    EXPECT_EQ(t.ids[0], s.tok.bos_id());
    EXPECT_EQ(std::count(t.mask.begin(), t.mask.end(), true), static_cast<long>(pieces.size()) + 2);  // bos + pieces + "\n"
    distinct.insert(t.ids);
  }
  EXPECT_EQ(distinct.size(), 2u);
  const auto small = training_config("small", s.demos, s.tok);
  EXPECT_EQ(small.vision.image_size, 64);
  EXPECT_EQ(small.chunk_size, 10);
  EXPECT_EQ(small.max_action_dim, 32);
  EXPECT_THROW(training_config("huge", s.demos, s.tok), std::invalid_argument);
}

// The loss of one batch against a second path: the noise and times drawn by hand from a
// generator with the same seed, the velocity of every flow copy through Pi0::head(state) on the
// untiled cache, the squared error summed with the balanced weights over the valid steps in loops.
TEST(Pi0Train, FlowMatchingErrorEqualsAHandComputedPath) {
  TinyRun s(3);
  TrainConfig cfg = quick(1);
  cfg.flow_samples = 2;
  Pi0Trainer trainer(*s.policy, s.tok, s.demos, cfg);
  const auto& c = s.policy->config();
  // a batch with a chunk that runs past its demo's end, so the valid mask matters
  std::vector<Pi0Batch> groups;
  for (std::int64_t step = 0; step < 50 && groups.empty(); ++step) {
    auto b = trainer.batch(step);
    if (b[0].valid.sum().item<double>() < static_cast<double>(b[0].valid.numel())) groups = std::move(b);
  }
  ASSERT_FALSE(groups.empty());
  const Pi0Batch& b = groups[0];
  const auto B = b.actions.size(0), H = c.chunk_size, A = c.max_action_dim, a = c.action_dim;
  ASSERT_EQ(b.state.sizes(), (std::vector<std::int64_t>{B, c.max_state_dim}));
  EXPECT_EQ(b.state.narrow(1, c.state_dim, c.max_state_dim - c.state_dim).abs().max().item<double>(), 0.0);
  EXPECT_EQ(b.actions.narrow(2, a, A - a).abs().max().item<double>(), 0.0);
  EXPECT_EQ((b.actions * (1 - b.valid)).abs().max().item<double>(), 0.0);
  // the chunk's first action is the demo's, MEAN_STD-normalised
  {
    const auto first = trainer.batch_draws(0)[0].samples[0];
    const auto b0 = trainer.batch(0)[0];
    const Demo& d = s.demos[first.first];
    const auto& st = s.policy->normalizer().features.at(c.action_key).stats;
    for (std::int64_t k = 0; k < a; ++k) {
      const double raw = d.actions[static_cast<std::size_t>(first.second * d.action_dim + k)];
      const double want = (raw - st.at("mean")[k]) / (st.at("std")[k] + s.policy->normalizer().eps);
      EXPECT_NEAR(b0.actions[0][0][k].item<double>(), want, 1e-5);
    }
  }

  const std::uint64_t seed = 1234;
  const auto weights = guard::smolvla::padding_weights(a, A, "balanced");
  torch::NoGradGuard ng;
  auto gen = at::detail::createCPUGenerator(seed);
  const auto err = flow_matching_error(*s.policy, b.inputs, b.state, b.actions, b.valid, 2, gen, weights);

  auto hand_gen = at::detail::createCPUGenerator(seed);
  const auto noise = torch::randn({2 * B, H, A}, hand_gen, torch::kFloat);
  const auto u = torch::rand({2 * B}, hand_gen, torch::kFloat);
  const auto cache = s.policy->encode(b.inputs).cache;  // batch B
  Pi0Head head = s.policy->head(b.state);
  double sum = 0, count = 0;
  for (std::int64_t m = 0; m < 2; ++m) {
    auto n_m = noise.narrow(0, m * B, B);
    auto t_m = (u.narrow(0, m * B, B).pow(1.0 / 1.5) * 0.999 + 0.001);
    auto x_t = t_m.view({B, 1, 1}) * n_m + (1 - t_m.view({B, 1, 1})) * b.actions;
    const auto v = head.velocity(x_t, t_m, cache, nullptr);
    const auto target = n_m - b.actions;
    for (std::int64_t i = 0; i < B; ++i)
      for (std::int64_t h = 0; h < H; ++h) {
        if (b.valid[i][h][0].item<double>() == 0) continue;
        count += 1;
        double real = 0, pad = 0;
        for (std::int64_t k = 0; k < A; ++k) {
          const double e = v[i][h][k].item<double>() - target[i][h][k].item<double>();
          (k < a ? real : pad) += e * e;
        }
        sum += real / a + pad / (A - a);
      }
  }
  EXPECT_EQ(err.valid_sum.item<double>(), count);
  EXPECT_LT(count, 2.0 * B * H);
  EXPECT_NEAR(err.err_sum.item<double>(), sum, 1e-5 * std::max(1.0, sum));
  // another draw (seed) gives another value: the comparison is not between constants
  auto gen2 = at::detail::createCPUGenerator(seed + 1);
  const auto err2 = flow_matching_error(*s.policy, b.inputs, b.state, b.actions, b.valid, 2, gen2, weights);
  EXPECT_GT(std::abs(err2.err_sum.item<double>() - sum), 1e-4);
  // and the state enters: a state that differs changes the error
  auto gen3 = at::detail::createCPUGenerator(seed);
  const auto err3 = flow_matching_error(*s.policy, b.inputs, b.state + 0.5, b.actions, b.valid, 2, gen3, weights);
  EXPECT_GT(std::abs(err3.err_sum.item<double>() - sum), 1e-6);
}

TEST(Pi0Train, LossGoesDownAndRunsWithOneSeedAreBitIdentical) {
  const TrainConfig cfg = quick(120);
  // fixed evaluation batches (steps never trained on), before and after
  const auto eval = [](Pi0Trainer& t) {
    double s = 0;
    for (int k = 0; k < 8; ++k) s += t.loss_of_step(100000 + k);
    return s / 8;
  };
  std::vector<double> losses[2];
  double before = 0, after = 0;
  std::vector<std::pair<std::string, at::Tensor>> final_params[2];
  for (int run = 0; run < 2; ++run) {
    TinyRun s(7);
    Pi0Trainer trainer(*s.policy, s.tok, s.demos, cfg);
    if (run == 0) before = eval(trainer);
    while (trainer.steps_done() < cfg.steps) {
      losses[run].push_back(trainer.step().loss);
      ASSERT_TRUE(std::isfinite(losses[run].back()));
    }
    if (run == 0) after = eval(trainer);
    final_params[run] = s.policy->named_parameters();
  }
  ASSERT_EQ(losses[0].size(), 120u);
  for (std::size_t i = 0; i < losses[0].size(); ++i) EXPECT_EQ(losses[0][i], losses[1][i]) << "step " << i;
  for (std::size_t i = 0; i < final_params[0].size(); ++i)
    EXPECT_TRUE(torch::equal(final_params[0][i].second, final_params[1][i].second)) << final_params[0][i].first;
  EXPECT_LT(after, 0.8 * before) << "before " << before << " after " << after;
  std::printf("held-out loss before %.4f after %.4f\n", before, after);
  // another seed: other batches and weights, another curve
  TinyRun other(8);
  TrainConfig cfg8 = cfg;
  cfg8.seed = 10;
  Pi0Trainer trainer(*other.policy, other.tok, other.demos, cfg8);
  EXPECT_NE(trainer.step().loss, losses[0][0]);
}

TEST(Pi0Train, RefusesSmolvlaFreezeAndMisfittingDemos) {
  TinyRun s(0);
  TrainConfig cfg = quick(1);
  cfg.freeze = "vision";
  EXPECT_THROW(Pi0Trainer(*s.policy, s.tok, s.demos, cfg), std::invalid_argument);
  cfg = quick(1);
  cfg.ema_decay = 0.99;  // the SmolVLA trainer's moving average: refused, not ignored
  try {
    Pi0Trainer(*s.policy, s.tok, s.demos, cfg);
    ADD_FAILURE() << "ema_decay accepted";
  } catch (const std::invalid_argument& e) {
    EXPECT_STREQ(e.what(), "pi0 trainer: ema_decay is the SmolVLA trainer's; Pi0's keeps no moving average (0)");
  }
  auto demos = s.demos;
  guard::smolvla::keep_state_dims(demos, 3);
  EXPECT_THROW(Pi0Trainer(*s.policy, s.tok, demos, quick(1)), std::invalid_argument);
}

// The job's folder: LeRobot pi0 layout that load_pi0 and the closed-loop loader read, the
// tokenizer in it, the loop's inputs equal to the trainer's; resume continues bit-exactly.
TEST(Pi0Train, JobFolderLoadsInTheLoopAndResumesExactly) {
  const auto dir = pi0_test::tmp_dir("train_job");
  const auto demos = synthetic_demos(4, 10, 5);
  write_demo_file(dir + "/demos.h5", demos);
  Pi0TrainJob job;
  job.demos_path = dir + "/demos.h5";
  job.config_name = "tiny";
  job.spm_vocab = 40;
  job.train = quick(6);
  job.train.log_every = 1;
  job.out_dir = dir + "/straight";
  const auto r = run_train_job(job);
  EXPECT_EQ(r.step, 6);
  EXPECT_TRUE(std::isfinite(r.loss));

  const std::string model_dir = dir + "/straight/checkpoints/last/pretrained_model";
  for (const char* f : {"config.json", "model.safetensors", "tokenizer.model", "train_config.json"})
    EXPECT_TRUE(fs::exists(fs::path(model_dir) / f)) << f;
  {
    std::ifstream f(model_dir + "/train_config.json");
    const auto j = nlohmann::json::parse(f);
    EXPECT_EQ(j.at("policy").at("type"), "pi0");
    EXPECT_EQ(j.at("steps"), 6);
    EXPECT_EQ(j.at("dataset").at("state_dims"), 5);
  }
  int lines = 0;
  {
    std::ifstream f(dir + "/straight/loss.jsonl");
    for (std::string line; std::getline(f, line);) ++lines;
  }
  EXPECT_EQ(lines, 6);

  Pi0LoadReport report;
  auto loaded = load_pi0(model_dir, &report);
  EXPECT_TRUE(report.unused_keys.empty());
  const auto& c = loaded->config();
  EXPECT_EQ(c.chunk_size, 5);
  EXPECT_EQ(c.state_dim, 5);
  // the normaliser is the demos' MEAN_STD
  const auto fitted = fit_normalizer(demos, c);
  EXPECT_EQ(loaded->normalizer().features.at(c.state_key).stats.at("mean"), fitted.features.at(c.state_key).stats.at("mean"));
  EXPECT_EQ(loaded->normalizer().features.at(c.action_key).stats.at("std"), fitted.features.at(c.action_key).stats.at("std"));
  // its tokenizer encodes the training instructions without unknown pieces
  Pi0Tokenizer tok(find_pi0_tokenizer(model_dir));
  EXPECT_EQ(tok.vocab_size(), c.vocab_size);
  for (const auto& text : kInstructions)
    for (auto id : tok.encode_plain(text)) EXPECT_NE(id, 1) << text;

  // the closed-loop policy: one observation of demo 1 at frame 3 gives the inputs the trainer builds
  auto lp = guard::rollout::load_loop_policy(model_dir);
  auto* p0 = dynamic_cast<guard::rollout::Pi0LoopPolicy*>(lp.get());
  ASSERT_NE(p0, nullptr);
  EXPECT_EQ(lp->identity().rfind("pi0-", 0), 0u);
  EXPECT_EQ(lp->chunk_size(), 5);
  const Demo& d = demos[1];
  const std::int64_t t0 = 3;
  guard::sim::Observation obs;
  obs.height = obs.width = 16;
  const std::size_t frame = 16 * 16 * 3;
  obs.agentview_rgb.assign(d.cameras[0].begin() + t0 * frame, d.cameras[0].begin() + (t0 + 1) * frame);
  obs.eye_in_hand_rgb.assign(d.cameras[1].begin() + t0 * frame, d.cameras[1].begin() + (t0 + 1) * frame);
  for (std::int64_t k = 0; k < 5; ++k) obs.robot_state[static_cast<std::size_t>(k)] = d.state[static_cast<std::size_t>(t0 * 5 + k)];
  obs.instruction = d.instruction;
  TrainConfig plain = quick(1);
  plain.shift_pixels = 0;
  plain.batch_size = 1;
  Pi0Trainer probe(*loaded, tok, demos, plain);
  bool compared = false;
  for (std::int64_t step = 0; step < 400 && !compared; ++step) {
    const auto draws = probe.batch_draws(step);
    if (draws[0].samples[0] != std::make_pair(std::size_t{1}, t0)) continue;
    const auto b = probe.batch(step)[0];
    const auto in = p0->inputs(obs);
    EXPECT_LT(pi0_test::max_abs_diff(in.images, b.inputs.images), 1e-6);
    EXPECT_TRUE(torch::equal(in.tokens, b.inputs.tokens));
    EXPECT_TRUE(torch::equal(in.token_mask, b.inputs.token_mask));
    EXPECT_LT(pi0_test::max_abs_diff(p0->state(obs), b.state), 1e-6);
    compared = true;
  }
  EXPECT_TRUE(compared);
  const auto enc = lp->encode(obs);
  EXPECT_EQ(static_cast<std::int64_t>(enc.cache.n_layers()), c.text.n_layers);

  // resume: 3 steps, then on to 6 from the checkpoint, equals the straight run
  job.out_dir = dir + "/resumed";
  job.train.steps = 3;
  run_train_job(job);
  job.train.steps = 6;
  job.resume = true;
  const auto r2 = run_train_job(job);
  EXPECT_EQ(r2.step, 6);
  EXPECT_EQ(r2.loss, r.loss);
  const auto a = weights_of(model_dir), b = weights_of(dir + "/resumed/checkpoints/last/pretrained_model");
  ASSERT_EQ(a.size(), b.size());
  for (const auto& [k, v] : a) EXPECT_TRUE(torch::equal(v, b.at(k))) << k;
  int resumed_lines = 0;
  {
    std::ifstream f(dir + "/resumed/loss.jsonl");
    for (std::string line; std::getline(f, line);) ++resumed_lines;
  }
  EXPECT_EQ(resumed_lines, 6);
}

// `guard train-policy --arch pi0`: a SmolVLA-only option is refused in one line; a tiny run writes a pi0 folder.
TEST(Pi0Train, CliTrainsPi0AndRefusesSmolvlaOnlyOptions) {
  const auto dir = pi0_test::tmp_dir("train_cli");
  write_demo_file(dir + "/demos.h5", synthetic_demos(2, 8, 2));
  const std::string base = std::string(GUARD_CLI_PATH) + " train-policy --arch pi0 --config tiny --demos " + dir +
                           "/demos.h5 --quiet --steps 2 --batch 2 --out " + dir + "/run";
  const auto run = [](const std::string& cmd, std::string& out) {
    out.clear();
    FILE* p = popen((cmd + " 2>&1").c_str(), "r");
    std::array<char, 512> buf{};
    while (fgets(buf.data(), buf.size(), p)) out += buf.data();
    return pclose(p);
  };
  std::string out;
  for (const std::string& opt : std::vector<std::string>{"--vlm-steps 5", "--tokenizer bpe", "--text-width 128", "--init " + dir,
                                                           "--ema-decay 0.999"}) {
    EXPECT_NE(run(base + " " + opt, out), 0) << opt;
    const std::string name = opt.substr(0, opt.find(' '));
    EXPECT_NE(out.find(name + " applies to --arch smolvla only"), std::string::npos) << out;
  }
  EXPECT_NE(run(base + " --freeze vision", out), 0);
  EXPECT_NE(out.find("--freeze vision applies to --arch smolvla only"), std::string::npos) << out;
  // and the reverse: a Pi0-only option under the default SmolVLA
  EXPECT_NE(run(std::string(GUARD_CLI_PATH) + " train-policy --config tiny --demos " + dir + "/demos.h5 --out " + dir +
                    "/smol --steps 1 --spm-vocab 40",
                out),
            0);
  EXPECT_NE(out.find("--spm-vocab applies to --arch pi0 only"), std::string::npos) << out;
  EXPECT_FALSE(fs::exists(dir + "/run/checkpoints"));

  ASSERT_EQ(run(base + " --spm-vocab 40", out), 0) << out;
  EXPECT_NE(out.find("\"arch\": \"pi0\""), std::string::npos) << out;
  EXPECT_EQ(guard::rollout::policy_folder_type(dir + "/run/checkpoints/last/pretrained_model"), "pi0");
  EXPECT_EQ(load_pi0(dir + "/run/checkpoints/last/pretrained_model")->config().chunk_size, 5);
}
