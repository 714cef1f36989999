// Pi0 in the closed loop, on a tiny random Pi0 written as a LeRobot folder
// with a sentencepiece model trained on the ten tabletop instructions:
//  - the chunk the monitored loop executes equals the Pi0 model's own
//    sampling from the same noise, on inputs built by a second path (the
//    model loaded again, images, tokens and state prepared in the test);
//  - the head is bound to the encoded observation's state: equal states give
//    equal velocities, a state that alone differs gives different ones, and
//    another thread's encode() changes neither;
//  - cameras map in order (agentview, eye-in-hand) and a third one is absent;
//  - collect_rollouts with two jobs writes a file check_rollout_file accepts
//    and read_rollout_dataset reads, with finite GUARD streams, equal to one job;
//  - `guard rollout --policy PI0_DIR` runs through the one loader, which
//    refuses a folder of another type in one line.
#include <gtest/gtest.h>
#include <torch/torch.h>

#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <map>
#include <thread>
#include <unistd.h>

#include "guard/core/flow_sampler.h"
#include "guard/eval/rollout_dataset.h"
#include "guard/policies/pi0/checkpoint.h"
#include "guard/policies/pi0/preprocess.h"
#include "guard/policies/pi0/tokenizer.h"
#include "guard/rollout/loop_policy_loader.h"
#include "guard/rollout/pi0_loop_policy.h"
#include "guard/rollout/rollout_schema.h"
#include "guard/rollout/runner.h"
#include "guard/sim/tasks.h"
#include "guard_test_config.h"

namespace fs = std::filesystem;
using guard::rollout::Pi0LoopPolicy;

namespace {

// A fresh folder under this process's root (build tree), removed when the process ends.
std::string tmp_dir(const std::string& name) {
  struct Root {
    fs::path path = fs::path(GUARD_BINARY_DIR) / "test_tmp" / ("pi0_loop_" + std::to_string(::getpid()));
    ~Root() {
      std::error_code ec;
      fs::remove_all(path, ec);
    }
  };
  static Root root;
  const auto d = root.path / name;
  fs::remove_all(d);
  fs::create_directories(d);
  return d.string();
}

// A unigram sentencepiece model over the tabletop instructions ("\n" one piece, as PaliGemma's).
std::string train_tabletop_tokenizer(const std::string& dir) {
  const std::string corpus = dir + "/corpus.txt";
  {
    std::ofstream f(corpus);
    for (int rep = 0; rep < 20; ++rep)
      for (const auto& t : guard::sim::tabletop_tasks()) f << t.instruction << "\n";
  }
  const std::string prefix = dir + "/spm";
  guard::pi0::train_sentencepiece({{"input", corpus}, {"model_prefix", prefix}, {"vocab_size", "40"},
                                   {"hard_vocab_limit", "false"}, {"model_type", "unigram"}, {"pad_id", "0"},
                                   {"unk_id", "1"}, {"bos_id", "2"}, {"eos_id", "3"}, {"user_defined_symbols", "\n"},
                                   {"normalization_rule_name", "identity"}, {"add_dummy_prefix", "false"},
                                   {"remove_extra_whitespaces", "false"}, {"minloglevel", "2"}});
  return prefix + ".model";
}

// Pi0Config::tiny() for the tabletop suite: the robot state (8, padded to 10), 4 of 6 action
// dims executed, 24 language slots, chunk 5 with all 5 executed.
guard::pi0::Pi0Config tabletop_config(std::int64_t vocab) {
  auto c = guard::pi0::Pi0Config::tiny();
  c.state_dim = guard::sim::kRobotStateDim;
  c.max_state_dim = 10;
  c.action_dim = 4;
  c.max_action_dim = 6;
  c.tokenizer_max_length = 24;
  c.vocab_size = std::max<std::int64_t>(c.vocab_size, vocab);
  return c;
}

// The folder, written once per test binary.
const std::string& pi0_folder() {
  static const std::string dir = [] {
    const auto root = tmp_dir("folder");
    const auto model = train_tabletop_tokenizer(root);
    guard::pi0::Pi0SaveOptions o;
    o.tokenizer_model = model;
    const auto ckpt = root + "/pi0";
    guard::pi0::write_random_pi0(ckpt, tabletop_config(guard::pi0::Pi0Tokenizer(model).vocab_size()), 23, o);
    return ckpt;
  }();
  return dir;
}

guard::rollout::RolloutConfig press_button_config() {
  guard::rollout::RolloutConfig c;
  c.tasks = {"press_button"};
  c.episodes_per_task = 2;
  c.seed = 5;
  c.n_samples = 2;
  c.probe.calib_start = 2;
  c.probe.calib_end = 4;
  return c;
}

double max_abs_diff(const at::Tensor& a, const at::Tensor& b) {
  return (a.to(torch::kDouble) - b.to(torch::kDouble)).abs().max().item<double>();
}

std::string run_command(const std::string& cmd, int* status) {
  FILE* pipe = popen((cmd + " 2>&1").c_str(), "r");
  if (!pipe) {
    *status = -1;
    return "";
  }
  std::string text;
  char buf[4096];
  while (std::size_t n = std::fread(buf, 1, sizeof(buf), pipe)) text.append(buf, n);
  *status = pclose(pipe);
  return text;
}

}  // namespace

TEST(Pi0Loop, LoopChunkEqualsThePolicysOwnSampling) {
  at::set_num_threads(1);
  auto policy = Pi0LoopPolicy::load(pi0_folder());
  const auto& c = policy->model().config();
  EXPECT_EQ(policy->n_action_steps(), 5);
  EXPECT_EQ(policy->n_flow_steps(), 10);
  EXPECT_EQ(policy->chunk_size(), 5);
  EXPECT_EQ(policy->action_dim(), 6);
  EXPECT_TRUE(policy->supports_embedding_target());
  EXPECT_EQ(policy->identity().rfind("pi0-", 0), 0u) << policy->identity();
  EXPECT_EQ(policy->identity().size(), 4u + 16u);

  auto rc = press_button_config();
  rc.episodes_per_task = 1;
  rc.variants = {guard::rollout::default_variants()[0], guard::rollout::default_variants()[5]};  // KV and embedding
  const auto r = guard::rollout::run_episode(*policy, rc, 0);
  ASSERT_TRUE(r.problems().empty());
  EXPECT_EQ(r.n_chunks, (r.length + 4) / 5);
  EXPECT_EQ(r.n_positions, 2 * 4 + 24);  // 4 patches per camera, 24 language slots, no state position
  EXPECT_EQ(r.expert_width, static_cast<int>(c.expert.width));
  EXPECT_EQ(r.embed_dim, static_cast<int>(c.text.width));
  for (const auto& v : r.variants)
    for (int t = 0; t < r.n_chunks; ++t) EXPECT_EQ(v.ok[t], 1) << v.name << " step " << t;

  // the second path: the folder loaded again, the first observation's inputs prepared here
  torch::NoGradGuard ng;
  auto ref = guard::pi0::load_pi0(pi0_folder());
  const guard::pi0::Pi0Tokenizer tok(guard::pi0::find_pi0_tokenizer(pi0_folder()));
  guard::sim::Env env(guard::rollout::episode_env_config(rc, 0));
  const auto obs = env.reset(r.seed);
  guard::pi0::Pi0Inputs in;
  std::vector<at::Tensor> cams;
  for (const auto* f : {&obs.agentview_rgb, &obs.eye_in_hand_rgb}) {
    auto u8 = torch::from_blob(const_cast<std::uint8_t*>(f->data()), {1, obs.height, obs.width, 3}, torch::kUInt8);
    cams.push_back(guard::pi0::preprocess_frames_u8(u8, c.vision.image_size));
  }
  in.images = torch::stack(cams, 1);
  const auto tokens = tok.encode(obs.instruction, c.tokenizer_max_length);
  ASSERT_TRUE(tokens.mask[0] && !tokens.mask.back()) << "the instruction should fit with padding";
  in.tokens = torch::tensor(tokens.ids, torch::kLong).view({1, -1});
  in.token_mask = torch::zeros({1, c.tokenizer_max_length}, torch::kBool);
  for (std::size_t i = 0; i < tokens.mask.size(); ++i) in.token_mask[0][static_cast<std::int64_t>(i)] = bool(tokens.mask[i]);
  auto raw = torch::from_blob(const_cast<float*>(obs.robot_state.data()), {1, guard::sim::kRobotStateDim}, torch::kFloat).clone();
  const auto state = ref->normalize_state(raw);
  ASSERT_EQ(state.size(1), 10);
  EXPECT_EQ(state.narrow(1, 8, 2).abs().max().item<float>(), 0.0f);  // zero padding

  const auto out = ref->encode(in);
  const auto enc = policy->encode(obs);
  ASSERT_EQ(enc.cache.n_layers(), out.cache.n_layers());
  for (std::int64_t l = 0; l < out.cache.n_layers(); ++l) {
    EXPECT_LT(max_abs_diff(enc.cache.keys[l], out.cache.keys[l]), 1e-6) << "layer " << l;
    EXPECT_LT(max_abs_diff(enc.cache.values[l], out.cache.values[l]), 1e-6) << "layer " << l;
  }
  EXPECT_EQ(enc.cache.kinds, out.cache.kinds);
  EXPECT_LT(max_abs_diff(enc.pooled, out.pooled), 1e-6);
  EXPECT_LT(max_abs_diff(Pi0LoopPolicy::head_of(enc).state(), state), 1e-6);

  // step 0's executed chunk (the monitored loop samples it inside GUARD's saliency pass)
  const auto noise = guard::rollout::chunk_noise(r.seed, 0, c.chunk_size, c.max_action_dim);
  const auto chunk = ref->sample(out.cache, state, noise);
  const auto actions = ref->unnormalize_actions(chunk)[0].narrow(1, 0, 4).clamp(-1.0, 1.0).contiguous();
  ASSERT_GE(r.executed_chunk.size(), static_cast<std::size_t>(c.chunk_size * 4));
  const auto loop = torch::from_blob(const_cast<float*>(r.executed_chunk.data()), {c.chunk_size, 4}, torch::kFloat);
  // tolerance 1e-5: the same float32 operations (the loop's pass runs them with autograd on)
  EXPECT_LT(max_abs_diff(loop, actions), 1e-5) << loop << "\n" << actions;
  EXPECT_GT(actions.abs().max().item<float>(), 0.0f);
  // the plain loop (no probe) executes the same chunk
  EXPECT_LT(max_abs_diff(guard::sample_flow(policy->head_for(enc), enc.cache, noise, 10), chunk), 1e-6);
}

TEST(Pi0Loop, HeadIsBoundToTheEncodedObservationsState) {
  at::set_num_threads(1);
  torch::NoGradGuard ng;
  auto policy = Pi0LoopPolicy::load(pi0_folder());
  guard::sim::EnvConfig ec;
  ec.task_id = "press_button";
  guard::sim::Env env(ec);
  const auto obs_a = env.reset(11);
  auto obs_b = obs_a;  // the same frames and instruction; only the state differs
  for (int i = 0; i < 3; ++i) obs_b.robot_state[static_cast<std::size_t>(i)] += 0.05f;

  const auto H = policy->chunk_size(), A = policy->action_dim();
  const auto x = guard::gaussian_noise({3, H, A}, 7);
  const auto t = torch::full({3}, 0.6);
  auto velocity_of_head = [&](guard::FlowActionHead& h, const guard::KVCache& cache) { return h.velocity(x, t, cache, nullptr); };

  // before any encode() on a thread, head() has no observation to be bound to
  std::thread([&] { EXPECT_THROW(policy->head(), std::logic_error); }).join();

  const auto enc_a = policy->encode(obs_a);
  const auto v_a = velocity_of_head(policy->head(), enc_a.cache);  // head() after encode(obs_a)
  const auto enc_b = policy->encode(obs_b);
  const auto v_b = velocity_of_head(policy->head(), enc_b.cache);  // head() after encode(obs_b)
  // the caches are equal (the state is not in Pi0's prefix) ...
  for (std::int64_t l = 0; l < enc_a.cache.n_layers(); ++l) EXPECT_EQ(max_abs_diff(enc_a.cache.keys[l], enc_b.cache.keys[l]), 0.0);
  // ... the velocities are not: the head read obs_b's state
  EXPECT_GT(max_abs_diff(v_a, v_b), 1e-4);
  // enc_a keeps its own head after encode(obs_b); an equal state gives the equal velocity
  EXPECT_EQ(max_abs_diff(velocity_of_head(policy->head_for(enc_a), enc_a.cache), v_a), 0.0);
  const auto enc_a2 = policy->encode(obs_a);
  EXPECT_EQ(max_abs_diff(velocity_of_head(policy->head(), enc_a2.cache), v_a), 0.0);
  // head_features reads the same head: velocity and the pre-velocity it projects
  const auto hf = policy->head_features(x, t, enc_b);
  EXPECT_EQ(max_abs_diff(hf.velocity, v_b), 0.0);
  EXPECT_EQ(hf.pre_velocity.sizes(), (std::vector<std::int64_t>{3, H, policy->model().config().expert.width}));
  // another thread's encode() leaves this thread's binding alone
  std::thread([&] { policy->encode(obs_b); }).join();
  EXPECT_EQ(max_abs_diff(velocity_of_head(policy->head(), enc_a2.cache), v_a), 0.0);
  // an observation encoded elsewhere carries no Pi0 head
  EXPECT_THROW(Pi0LoopPolicy::head_of(guard::rollout::EncodedObservation{}), std::invalid_argument);
}

TEST(Pi0Loop, CamerasMapInOrderAndAThirdIsAbsent) {
  at::set_num_threads(1);
  torch::NoGradGuard ng;
  const auto model_file = guard::pi0::find_pi0_tokenizer(pi0_folder());
  auto c = tabletop_config(guard::pi0::Pi0Tokenizer(model_file).vocab_size());
  c.n_cameras = 3;
  c.camera_keys.push_back("observation.images.right_wrist_0_rgb");
  Pi0LoopPolicy policy(std::make_unique<guard::pi0::Pi0>(c, 3), guard::pi0::Pi0Tokenizer(model_file));
  guard::sim::EnvConfig ec;
  ec.task_id = "open_drawer";
  guard::sim::Env env(ec);
  const auto obs = env.reset(2);
  const auto in = policy.inputs(obs);
  ASSERT_EQ(in.images.sizes(), (std::vector<std::int64_t>{1, 3, 3, 16, 16}));
  EXPECT_EQ(in.camera_present, (std::vector<bool>{true, true, false}));
  auto frame = [&](const std::vector<std::uint8_t>& f) {
    auto u8 = torch::from_blob(const_cast<std::uint8_t*>(f.data()), {1, obs.height, obs.width, 3}, torch::kUInt8);
    return guard::pi0::preprocess_frames_u8(u8, 16)[0];
  };
  EXPECT_EQ(max_abs_diff(in.images[0][0], frame(obs.agentview_rgb)), 0.0);
  EXPECT_EQ(max_abs_diff(in.images[0][1], frame(obs.eye_in_hand_rgb)), 0.0);
  EXPECT_EQ(in.images[0][2].max().item<float>(), -1.0f);
  const auto enc = policy.encode(obs);
  for (std::int64_t i = 0; i < 12; ++i) {
    const auto want = i < 8 ? guard::TokenKind::kVisual : guard::TokenKind::kPadding;
    EXPECT_EQ(enc.cache.kinds[static_cast<std::size_t>(i)], want) << "position " << i;
  }
  const auto H = policy.chunk_size(), A = policy.action_dim();
  const auto v = policy.head_for(enc).velocity(guard::gaussian_noise({1, H, A}, 1), torch::full({1}, 0.5), enc.cache, nullptr);
  EXPECT_TRUE(torch::isfinite(v).all().item<bool>());
}

TEST(Pi0Loop, TwoJobsWriteACheckedReadableFileEqualToOneJob) {
  at::set_num_threads(1);
  auto policy = Pi0LoopPolicy::load(pi0_folder());
  const auto rc = press_button_config();
  const auto dir = tmp_dir("collect");
  const std::string two = dir + "/jobs2.h5", one = dir + "/jobs1.h5";
  const auto s2 = guard::rollout::collect_rollouts(*policy, rc, two, false, {}, 2);
  const auto s1 = guard::rollout::collect_rollouts(*policy, rc, one, false, {}, 1);
  EXPECT_EQ(s2.episodes, 2);
  EXPECT_EQ(s1.episodes, 2);

  const auto check = guard::rollout::check_rollout_file(two);
  EXPECT_EQ(check.episodes, 2);
  EXPECT_EQ(check.variants.size(), guard::rollout::default_variants().size());
  EXPECT_TRUE(check.baselines);
  EXPECT_EQ(check.n_samples, 2);

  const auto d2 = guard::eval::read_rollout_dataset(two), d1 = guard::eval::read_rollout_dataset(one);
  ASSERT_EQ(d2.set.size(), 2u);
  ASSERT_EQ(d1.set.size(), 2u);
  EXPECT_TRUE(d2.set.problems().empty());
  std::map<std::string, const guard::RolloutFeatures*> by_id;
  for (const auto& e : d1.set.rollouts) by_id[e.id] = &e;
  for (const auto& e : d2.set.rollouts) {
    const auto& g = e.stream(guard::streams::kGuard);
    ASSERT_GT(g.length(), 0u);
    for (float v : g.data) ASSERT_TRUE(std::isfinite(v)) << e.id;
    ASSERT_TRUE(by_id.count(e.id)) << e.id;
    const auto* o = by_id[e.id];
    for (const auto& [name, s] : e.streams) EXPECT_EQ(s.data, o->stream(name).data) << e.id << " " << name;
  }
}

TEST(Pi0Loop, CliRolloutLoadsAPi0FolderAndTheLoaderRefusesAnotherType) {
  EXPECT_EQ(guard::rollout::policy_folder_type(pi0_folder()), "pi0");
  const auto dir = tmp_dir("cli");
  const std::string out = dir + "/rollouts.h5";
  int status = 0;
  const std::string cmd = std::string(GUARD_CLI_PATH) + " rollout --policy " + pi0_folder() +
                          " --episodes 1 --tasks press_button --samples 2 --variants kv_top_10 --out " + out;
  const auto text = run_command(cmd, &status);
  ASSERT_EQ(status, 0) << cmd << "\n" << text;
  const auto check = guard::rollout::check_rollout_file(out);
  EXPECT_EQ(check.episodes, 1);
  const auto data = guard::eval::read_rollout_dataset(out);
  ASSERT_EQ(data.set.size(), 1u);
  for (float v : data.set.rollouts[0].stream(guard::streams::kGuard).data) ASSERT_TRUE(std::isfinite(v));
  EXPECT_NE(data.fingerprint.find("\"pi0-"), std::string::npos) << data.fingerprint;

  // a folder of another type: one line naming the file, the field and what is expected
  const auto bad = dir + "/act";
  fs::create_directories(bad);
  std::ofstream(bad + "/config.json") << R"({"type": "act", "chunk_size": 10})";
  const std::string want = bad + "/config.json: field 'type' = \"act\", expected \"smolvla\" or \"pi0\"";
  try {
    guard::rollout::load_loop_policy(bad);
    FAIL() << "an act folder was loaded";
  } catch (const std::runtime_error& e) {
    EXPECT_EQ(std::string(e.what()), want);
  }
  std::ofstream(bad + "/config.json") << R"({"chunk_size": 10})";
  EXPECT_THROW(guard::rollout::policy_folder_type(bad), std::runtime_error);
  fs::remove(bad + "/config.json");
  try {
    guard::rollout::policy_folder_type(bad);
    FAIL();
  } catch (const std::runtime_error& e) {
    EXPECT_NE(std::string(e.what()).find(bad + "/config.json"), std::string::npos) << e.what();
  }
  std::ofstream(bad + "/config.json") << R"({"type": "act"})";
  const auto refused = run_command(std::string(GUARD_CLI_PATH) + " rollout --policy " + bad + " --out " + dir + "/x.h5", &status);
  EXPECT_NE(status, 0);
  EXPECT_NE(refused.find(want), std::string::npos) << refused;
}
