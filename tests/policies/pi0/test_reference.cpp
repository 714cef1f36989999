// The C++ Pi0 against the independent Python reference
// (scripts/reference/pi0_reference.py, float64, written from the notes): prefix
// KV cache, pooled prefix state, one velocity and a 10-step chunk within 1e-4
// on small random checkpoints in LeRobot's layout (with and without the
// "model." prefix, older time_mlp names, a tied embedding, BF16 storage, a
// GQA config with an absent camera); and the reference's deliberate mask and
// RoPE bugs are caught (the comparison can fail).
#include <gtest/gtest.h>
#include <torch/torch.h>

#include <cstdlib>
#include <map>

#include "guard/io/safetensors.h"
#include "guard/policies/pi0/checkpoint.h"
#include "guard/policies/tensor_io.h"
#include "guard_test_config.h"
#include "policies/pi0/fixtures.h"

using namespace guard;
using namespace guard::pi0;
using pi0_test::max_abs_diff;

namespace {

struct Run {
  std::map<std::string, at::Tensor> expected;
  Pi0PrefixOutput prefix;
  at::Tensor velocity, chunk;
};

const double kTol = 1e-4;

// Loads dir, runs both sides on the same inputs (B = 2) and returns the C++ outputs with the reference's.
Run run_both(const std::string& dir, const std::vector<bool>& present, std::int64_t n_real, const std::string& flags = "") {
  auto q = load_pi0(dir);
  const auto& c = q->config();
  const std::int64_t B = 2, H = c.chunk_size, A = c.max_action_dim;
  auto in = pi0_test::inputs(c, B, n_real, 21);
  in.camera_present = present;
  auto state = gaussian_noise({B, c.max_state_dim}, 22);
  auto x_t = gaussian_noise({B, H, A}, 23);
  auto t = torch::tensor({0.3f, 0.85f});
  auto noise = gaussian_noise({B, H, A}, 24);
  auto cp = torch::zeros({c.n_cameras});
  for (std::int64_t i = 0; i < c.n_cameras; ++i) cp[i] = present[i] ? 1.0 : 0.0;
  std::map<std::string, io::StTensor> inputs{{"images", from_tensor(in.images)},
                                             {"tokens", from_tensor(in.tokens.to(torch::kFloat), "I64")},
                                             {"token_mask", from_tensor(in.token_mask.to(torch::kFloat))},
                                             {"state", from_tensor(state)},
                                             {"x_t", from_tensor(x_t)},
                                             {"t", from_tensor(t)},
                                             {"noise", from_tensor(noise)},
                                             {"camera_present", from_tensor(cp)}};
  io::write_safetensors(dir + "/inputs.safetensors", inputs);
  const std::string cmd = std::string(GUARD_SYSTEM_PYTHON) + " " + GUARD_SOURCE_DIR + "/scripts/reference/pi0_reference.py " +
                          dir + " " + dir + "/inputs.safetensors " + dir + "/expected.safetensors " + flags;
  EXPECT_EQ(std::system(cmd.c_str()), 0) << cmd;
  Run r;
  r.expected = to_tensors(io::read_safetensors(dir + "/expected.safetensors"));
  r.prefix = q->encode(in);
  r.velocity = q->head(state).velocity(x_t, t, r.prefix.cache, nullptr);
  r.chunk = q->sample(r.prefix.cache, state, noise);
  return r;
}

// Largest difference over the valid cache positions of every layer (keys and values).
double cache_diff(const Run& r) {
  std::vector<std::int64_t> idx;
  for (std::size_t i = 0; i < r.prefix.cache.kinds.size(); ++i)
    if (r.prefix.cache.kinds[i] != TokenKind::kPadding) idx.push_back(static_cast<std::int64_t>(i));
  auto sel = torch::tensor(idx, torch::kLong);
  double d = 0;
  for (std::int64_t l = 0; l < r.prefix.cache.n_layers(); ++l) {
    const auto s = std::to_string(l);
    d = std::max(d, max_abs_diff(r.prefix.cache.keys[l].index_select(2, sel), r.expected.at("prefix.k." + s).index_select(2, sel)));
    d = std::max(d, max_abs_diff(r.prefix.cache.values[l].index_select(2, sel), r.expected.at("prefix.v." + s).index_select(2, sel)));
  }
  return d;
}

void expect_match(const Run& r) {
  EXPECT_LT(cache_diff(r), kTol);
  EXPECT_LT(max_abs_diff(r.prefix.pooled, r.expected.at("pooled")), kTol);
  EXPECT_LT(max_abs_diff(r.velocity, r.expected.at("velocity")), kTol);
  EXPECT_LT(max_abs_diff(r.chunk, r.expected.at("chunk")), kTol);
  // non-trivial values (a zero model would match anything)
  EXPECT_GT(r.velocity.abs().max().item<double>(), 0.05);
  EXPECT_GT(r.chunk.abs().max().item<double>(), 0.05);
  std::printf("cache %.2e  pooled %.2e  velocity %.2e  chunk %.2e (max |chunk| %.3f)\n", cache_diff(r),
              max_abs_diff(r.prefix.pooled, r.expected.at("pooled")), max_abs_diff(r.velocity, r.expected.at("velocity")),
              max_abs_diff(r.chunk, r.expected.at("chunk")), r.chunk.abs().max().item<double>());
}

}  // namespace

TEST(Pi0Reference, TinyCheckpointMatches) {
  const auto dir = pi0_test::tmp_dir("ref_tiny");
  write_random_pi0(dir, Pi0Config::tiny(), 31);
  expect_match(run_both(dir, {true, true}, 4));
}

TEST(Pi0Reference, LeRobotKeyVariantsMatch) {
  // no "model." prefix, time_mlp_* names, embed_tokens absent (lm_head), BF16, no guard metadata
  // (so the PaliGemma defaults apply: head dim 256 would not fit, hence a config with head_dim 256).
  auto c = Pi0Config::tiny();
  c.text.head_dim = c.expert.head_dim = 256;
  c.text.n_heads = 2;
  c.expert.n_heads = 2;
  c.vision.n_heads = 16;
  c.vision.width = 32;
  const auto dir = pi0_test::tmp_dir("ref_variants");
  Pi0SaveOptions o;
  o.model_prefix = false;
  o.legacy_time_mlp_names = true;
  o.tied_embedding = true;
  o.bf16 = true;
  o.guard_metadata = false;
  write_random_pi0(dir, c, 32, o);
  Pi0LoadReport report;
  load_pi0(dir, &report);
  EXPECT_TRUE(report.embed_from_lm_head);
  EXPECT_EQ(report.dtype_counts.at("BF16"), report.n_tensors);
  expect_match(run_both(dir, {true, true}, 3));
}

TEST(Pi0Reference, GroupedQueryConfigWithAnAbsentCameraMatches) {
  auto c = Pi0Config::tiny();
  c.text.n_kv_heads = c.expert.n_kv_heads = 2;
  c.n_cameras = 3;
  c.camera_keys.push_back("observation.images.right_wrist_0_rgb");
  c.chunk_size = c.n_action_steps = 7;
  const auto dir = pi0_test::tmp_dir("ref_gqa");
  write_random_pi0(dir, c, 33);
  expect_match(run_both(dir, {true, false, true}, 2));
}

TEST(Pi0Reference, DeliberateMaskAndRopeBugsAreCaught) {
  const auto dir = pi0_test::tmp_dir("ref_bugs");
  write_random_pi0(dir, Pi0Config::tiny(), 34);
  for (const char* flag : {"--bug-mask", "--bug-rope"}) {
    auto r = run_both(dir, {true, true}, 4, flag);
    // the prefix is untouched by either bug; the velocity and chunk are not
    EXPECT_LT(cache_diff(r), kTol) << flag;
    const double dv = max_abs_diff(r.velocity, r.expected.at("velocity"));
    const double dc = max_abs_diff(r.chunk, r.expected.at("chunk"));
    std::printf("%s: velocity %.3e, chunk %.3e (tolerance %.0e)\n", flag, dv, dc, kTol);
    EXPECT_GT(dv, 100 * kTol) << flag;
    EXPECT_GT(dc, 100 * kTol) << flag;
  }
}
