// Tests of SmolVLA checkpoints: the LeRobot layout round-trips exactly
// (including BF16 tensors and the real even/odd k/v_proj shapes), bad
// checkpoints give one-line errors, and the independent Python reference
// (Debian's python3-torch) reproduces the prefix KV, velocity and chunk.
#include <gtest/gtest.h>
#include <torch/torch.h>

#include <cstdlib>
#include <filesystem>
#include <fstream>

#include "guard/io/safetensors.h"
#include "guard/policies/smolvla/checkpoint.h"
#include "guard/policies/tensor_io.h"
#include "guard_test_config.h"
#include "policies/smolvla/fixtures.h"

using namespace guard::smolvla;
namespace fs = std::filesystem;

namespace {

std::string tmp_dir(const std::string& name) {
  auto p = fs::path(GUARD_BINARY_DIR) / "test_tmp" / name;
  fs::remove_all(p);
  fs::create_directories(p.parent_path());
  return p.string();
}

std::unique_ptr<SmolVLA> tiny_policy(std::uint64_t seed) {
  auto p = std::make_unique<SmolVLA>(SmolVLAConfig::tiny(), seed);
  auto& n = p->normalizer();
  n.features["observation.state"] = {NormMode::kMeanStd, {{"mean", {0.1f, 0.2f, 0.3f, 0.4f, 0.5f}}, {"std", {1, 2, 3, 4, 5}}}};
  n.features["action"] = {NormMode::kMinMax, {{"min", {-1, -2, -3, -4}}, {"max", {1, 2, 3, 4}}}};
  return p;
}

std::string error_of(const std::string& dir) {
  try {
    load_smolvla(dir);
  } catch (const std::exception& e) {
    return e.what();
  }
  return "";
}

double max_abs_diff(const torch::Tensor& a, const torch::Tensor& b) { return (a - b).abs().max().item<double>(); }

}  // namespace

TEST(SmolvlaCheckpoint, RoundTripsExactlyWithLerobotDtypes) {
  auto p = tiny_policy(1);
  const auto dir = tmp_dir("ckpt_roundtrip");
  save_smolvla(*p, dir, {true});
  LoadReport report;
  auto q = load_smolvla(dir, &report);
  EXPECT_TRUE(report.unused_keys.empty());
  EXPECT_GT(report.dtype_counts["BF16"], 0);
  EXPECT_GT(report.dtype_counts["F32"], 0);
  // The real dtype mix: odd (cross) expert k_proj F32 with [kv, kv]; even BF16 with [kv, width].
  auto header = guard::io::read_safetensors_header(dir + "/model.safetensors");
  const std::string L = "model.vlm_with_expert.lm_expert.layers.";
  EXPECT_EQ(header.at(L + "1.self_attn.k_proj.weight").dtype, "F32");
  EXPECT_EQ(header.at(L + "1.self_attn.k_proj.weight").shape, (std::vector<std::int64_t>{32, 32}));
  EXPECT_EQ(header.at(L + "0.self_attn.k_proj.weight").dtype, "BF16");
  EXPECT_EQ(header.at(L + "0.self_attn.k_proj.weight").shape, (std::vector<std::int64_t>{32, 48}));
  EXPECT_EQ(header.at("model.action_in_proj.weight").dtype, "F32");
  // Config, normaliser and (BF16-rounded) weights come back.
  const auto& a = p->config();
  const auto& b = q->config();
  EXPECT_EQ(b.prefix.vision.image_size, a.prefix.vision.image_size);
  EXPECT_EQ(b.prefix.vision.scale_factor, a.prefix.vision.scale_factor);
  EXPECT_EQ(b.prefix.text.n_heads, a.prefix.text.n_heads);
  EXPECT_EQ(b.expert.width, a.expert.width);
  EXPECT_EQ(b.expert.chunk_size, a.expert.chunk_size);
  EXPECT_EQ(b.state_dim, a.state_dim);
  EXPECT_EQ(b.action_dim, a.action_dim);
  EXPECT_EQ(b.camera_keys, a.camera_keys);
  EXPECT_EQ(q->normalizer().features.at("action").mode, NormMode::kMinMax);
  EXPECT_EQ(q->normalizer().features.at("observation.state").stats.at("std"), (std::vector<float>{1, 2, 3, 4, 5}));
  auto pa = p->named_parameters(), pb = q->named_parameters();
  ASSERT_EQ(pa.size(), pb.size());
  for (std::size_t i = 0; i < pa.size(); ++i) {
    ASSERT_EQ(pa[i].first, pb[i].first);
    const bool bf = header.at(pa[i].first).dtype == "BF16";
    auto expect = bf ? pa[i].second.to(torch::kBFloat16).to(torch::kFloat) : pa[i].second;
    EXPECT_TRUE(torch::equal(pb[i].second, expect)) << pa[i].first;
  }
  // Saving the loaded policy again gives byte-identical weights.
  const auto dir2 = tmp_dir("ckpt_roundtrip2");
  save_smolvla(*q, dir2, {true});
  std::ifstream f1(dir + "/model.safetensors", std::ios::binary), f2(dir2 + "/model.safetensors", std::ios::binary);
  std::string s1((std::istreambuf_iterator<char>(f1)), {}), s2((std::istreambuf_iterator<char>(f2)), {});
  EXPECT_EQ(s1, s2);
  // And it runs.
  auto in = smolvla_test::tiny_inputs(b, 1, 5, 3);
  auto chunk = q->sample(q->encode(in).cache, guard::gaussian_noise({1, b.expert.chunk_size, b.expert.max_action_dim}, 4));
  EXPECT_TRUE(torch::isfinite(chunk).all().item<bool>());
}

TEST(SmolvlaCheckpoint, KeysWithoutModelPrefixAndUnusedKeys) {
  auto p = tiny_policy(2);
  const auto dir = tmp_dir("ckpt_noprefix");
  save_smolvla(*p, dir);
  auto st = guard::io::read_safetensors(dir + "/model.safetensors");
  std::map<std::string, guard::io::StTensor> renamed;
  for (auto& kv : st.tensors) renamed[kv.first.substr(6)] = kv.second;  // drop "model."
  renamed["lm_head.weight"] = {"F32", {2}, {1, 2}};
  guard::io::write_safetensors(dir + "/model.safetensors", renamed, st.metadata);
  LoadReport report;
  auto q = load_smolvla(dir, &report);
  EXPECT_EQ(report.unused_keys, (std::vector<std::string>{"model.lm_head.weight"}));
  EXPECT_TRUE(torch::equal(q->named_parameters()[0].second, p->named_parameters()[0].second));
}

TEST(SmolvlaCheckpoint, BadCheckpointsGiveOneLineErrors) {
  auto p = tiny_policy(3);
  const auto dir = tmp_dir("ckpt_bad");
  save_smolvla(*p, dir);
  auto st = guard::io::read_safetensors(dir + "/model.safetensors");
  const std::string key = "model.vlm_with_expert.lm_expert.layers.1.self_attn.v_proj.weight";
  // Wrong shape.
  auto wrong = st.tensors;
  wrong[key] = {"F32", {32, 48}, std::vector<float>(32 * 48, 0.f)};
  guard::io::write_safetensors(dir + "/model.safetensors", wrong, st.metadata);
  auto e = error_of(dir);
  EXPECT_NE(e.find(key), std::string::npos) << e;
  EXPECT_NE(e.find("[32, 48]"), std::string::npos) << e;
  EXPECT_NE(e.find("expected [32, 32]"), std::string::npos) << e;
  EXPECT_EQ(e.find('\n'), std::string::npos);
  // Missing tensor.
  auto missing = st.tensors;
  missing.erase(key);
  guard::io::write_safetensors(dir + "/model.safetensors", missing, st.metadata);
  e = error_of(dir);
  EXPECT_NE(e.find("missing tensor '" + key + "'"), std::string::npos) << e;
  // Truncated file.
  guard::io::write_safetensors(dir + "/model.safetensors", st.tensors, st.metadata);
  fs::resize_file(dir + "/model.safetensors", fs::file_size(dir + "/model.safetensors") - 10);
  e = error_of(dir);
  EXPECT_NE(e.find("model.safetensors"), std::string::npos) << e;
  EXPECT_NE(e.find("truncated"), std::string::npos) << e;
  // Wrong policy type.
  guard::io::write_safetensors(dir + "/model.safetensors", st.tensors, st.metadata);
  {
    std::ifstream f(dir + "/config.json");
    std::string s((std::istreambuf_iterator<char>(f)), {});
    s.replace(s.find("\"smolvla\""), 9, "\"pi0\"");
    std::ofstream(dir + "/config.json") << s;
  }
  e = error_of(dir);
  EXPECT_NE(e.find("config.json: field 'type'"), std::string::npos) << e;
  // No folder at all.
  e = error_of(dir + "_nope");
  EXPECT_NE(e.find("config.json: cannot open"), std::string::npos) << e;
}

// Sizes read from a checkpoint are checked before anything divides by them or sizes a
// layer with them (a head_dim of 0 used to end the process with SIGFPE).
TEST(SmolvlaCheckpoint, BadSizesAreOneLineErrorsNotCrashes) {
  auto p = tiny_policy(4);
  const auto dir = tmp_dir("ckpt_sizes");
  save_smolvla(*p, dir);
  const auto st = guard::io::read_safetensors(dir + "/model.safetensors");
  auto with_meta = [&](const std::string& key, const std::string& value) {
    auto meta = st.metadata;
    meta[key] = value;
    guard::io::write_safetensors(dir + "/model.safetensors", st.tensors, meta);
    return error_of(dir);
  };
  for (const std::string bad : {"0", "-3", "abc", "4x", "", "99999999999999999999"}) {
    const auto e = with_meta("guard.text.head_dim", bad);
    EXPECT_NE(e.find("model.safetensors: metadata 'guard.text.head_dim' = \"" + bad + "\", expected a positive integer"),
              std::string::npos) << e;
    EXPECT_EQ(e.find('\n'), std::string::npos);
  }
  // a head_dim that does not divide the query projection's rows
  auto e = with_meta("guard.text.head_dim", "7");
  EXPECT_NE(e.find("q_proj.weight' has"), std::string::npos) << e;
  EXPECT_NE(e.find("expected a positive multiple of guard.text.head_dim = 7"), std::string::npos) << e;
  e = with_meta("guard.vision.n_heads", "0");
  EXPECT_NE(e.find("metadata 'guard.vision.n_heads' = \"0\""), std::string::npos) << e;
  e = with_meta("guard.text.rms_norm_eps", "nan");
  EXPECT_NE(e.find("metadata 'guard.text.rms_norm_eps' = \"nan\", expected a positive finite number"), std::string::npos) << e;
  // a patch embedding of width 0
  auto tensors = st.tensors;
  const std::string pe = "model.vlm_with_expert.vlm.model.vision_model.embeddings.patch_embedding.weight";
  ASSERT_TRUE(tensors.count(pe)) << "fixture key changed";
  auto shape = tensors[pe].shape;
  shape[0] = 0;
  tensors[pe] = {"F32", shape, {}};
  guard::io::write_safetensors(dir + "/model.safetensors", tensors, st.metadata);
  e = error_of(dir);
  EXPECT_NE(e.find("patch_embedding.weight' has 0 along axis 0, expected >= 1"), std::string::npos) << e;
  // the original loads
  guard::io::write_safetensors(dir + "/model.safetensors", st.tensors, st.metadata);
  EXPECT_NO_THROW(load_smolvla(dir));
}

TEST(SmolvlaCheckpoint, NormalizerInvertsLikeLerobot) {
  auto p = tiny_policy(4);
  auto s = torch::tensor({{1.0f, 2.0f, 3.0f, 4.0f, 5.0f}});
  auto n = p->normalize_state(s);
  ASSERT_EQ(n.sizes(), (std::vector<std::int64_t>{1, 8}));
  EXPECT_NEAR(n[0][1].item<double>(), (2.0 - 0.2) / (2.0 + 1e-8), 1e-6);
  EXPECT_EQ(n[0][7].item<float>(), 0.0f);  // padding
  auto chunk = torch::zeros({1, 6, 8});
  chunk[0][0][1] = 0.5;
  auto a = p->unnormalize_actions(chunk);
  ASSERT_EQ(a.sizes(), (std::vector<std::int64_t>{1, 6, 4}));
  EXPECT_NEAR(a[0][0][1].item<double>(), (0.5 + 1) * 0.5 * 4 - 2, 1e-6);  // MIN_MAX inverse
}

TEST(SmolvlaCheckpoint, MatchesIndependentPythonReference) {
  auto p = tiny_policy(5);
  const auto dir = tmp_dir("ckpt_reference");
  save_smolvla(*p, dir, {true});
  auto q = load_smolvla(dir);
  const auto& c = q->config();
  const std::int64_t B = 2, H = c.expert.chunk_size, A = c.expert.max_action_dim;
  auto in = smolvla_test::tiny_inputs(c, B, 5, 6);
  in.camera_present = {true, true};
  auto x_t = guard::gaussian_noise({B, H, A}, 7);
  auto t = torch::tensor({0.3f, 0.85f});
  auto noise = guard::gaussian_noise({B, H, A}, 8);
  std::map<std::string, guard::io::StTensor> inputs{
      {"images", guard::from_tensor(in.images)},
      {"tokens", guard::from_tensor(in.tokens.to(torch::kFloat), "I64")},
      {"token_mask", guard::from_tensor(in.token_mask.to(torch::kFloat))},
      {"state", guard::from_tensor(in.state)},
      {"x_t", guard::from_tensor(x_t)},
      {"t", guard::from_tensor(t)},
      {"noise", guard::from_tensor(noise)},
      {"camera_present", guard::from_tensor(torch::ones({2}))}};
  guard::io::write_safetensors(dir + "/inputs.safetensors", inputs);
  const std::string cmd = std::string(GUARD_SYSTEM_PYTHON) + " " + GUARD_SOURCE_DIR +
                          "/scripts/reference/smolvla_reference.py " + dir + " " + dir + "/inputs.safetensors " + dir +
                          "/expected.safetensors";
  ASSERT_EQ(std::system(cmd.c_str()), 0) << cmd;
  auto expected = guard::to_tensors(guard::io::read_safetensors(dir + "/expected.safetensors"));
  auto out = q->encode(in);
  // Tolerance: float32 on both sides with different operation orders; values are O(1).
  const double tol = 2e-4;
  for (std::int64_t l = 0; l < out.cache.n_layers(); ++l) {
    const double scale_k = 1.0 + expected.at("prefix.k." + std::to_string(l)).abs().max().item<double>();
    EXPECT_LT(max_abs_diff(out.cache.keys[l], expected.at("prefix.k." + std::to_string(l))), tol * scale_k) << l;
    EXPECT_LT(max_abs_diff(out.cache.values[l], expected.at("prefix.v." + std::to_string(l))), tol * scale_k) << l;
  }
  auto v = q->expert().velocity(x_t, t, out.cache, nullptr);
  EXPECT_LT(max_abs_diff(v, expected.at("velocity")), tol);
  auto chunk = q->sample(out.cache, noise);
  EXPECT_LT(max_abs_diff(chunk, expected.at("chunk")), tol);
  EXPECT_GT(chunk.abs().max().item<double>(), 0.1);
}
