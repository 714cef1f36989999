// Tests of SmolVLA checkpoints: the LeRobot layout round-trips exactly
// (including BF16 tensors and the real even/odd k/v_proj shapes), bad
// checkpoints give one-line errors, and the independent Python reference
// (Debian's python3-torch) reproduces the prefix KV, velocity and chunk.
#include <gtest/gtest.h>
#include <nlohmann/json.hpp>
#include <sys/stat.h>
#include <torch/torch.h>

#include <cmath>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <functional>
#include <limits>

#include "guard/io/safetensors.h"
#include "guard/policies/smolvla/checkpoint.h"
#include "guard/policies/smolvla/tokenizer.h"
#include "guard/policies/tensor_io.h"
#include "guard_test_config.h"
#include "io/nonregular_files.h"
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

nlohmann::json read_json_file(const std::string& path) {
  std::ifstream f(path);
  return nlohmann::json::parse(f);
}

void write_json_file(const std::string& path, const nlohmann::json& j) { std::ofstream(path) << j.dump(2); }

// The error of loading dir after edit(j) on a copy of one of its JSON files (restored afterwards).
std::string error_with_edit(const std::string& dir, const std::string& file, const std::function<void(nlohmann::json&)>& edit) {
  const std::string path = dir + "/" + file;
  const auto original = read_json_file(path);
  auto j = original;
  edit(j);
  write_json_file(path, j);
  const auto e = error_of(dir);
  write_json_file(path, original);
  return e;
}

}  // namespace

TEST(SmolvlaCheckpoint, RoundTripsExactlyWithLerobotDtypes) {
  auto p = tiny_policy(1);
  const auto dir = tmp_dir("ckpt_roundtrip");
  save_smolvla(*p, dir, {true, ""});  // LeRobot's dtype mix, no tokenizer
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
  save_smolvla(*q, dir2, {true, ""});  // LeRobot's dtype mix, no tokenizer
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
  save_smolvla(*p, dir, {true, ""});  // LeRobot's dtype mix, no tokenizer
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
  // LeRobot runs the expert in bf16: against its actions the stated tolerance is
  // 1e-2 x (1 + max |chunk|) (LerobotFolder.Bf16ExpertAgreesWithinTheStatedTolerance, which
  // runs this reference with --expert-bf16).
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

// NaN or Inf weights are one line naming the file and the tensor when the policy
// loads (they used to load silently, then every episode failed on non-finite actions).
TEST(SmolvlaCheckpoint, NonFiniteWeightsAreOneLineErrors) {
  auto p = tiny_policy(6);
  const auto dir = tmp_dir("ckpt_nonfinite");
  save_smolvla(*p, dir, {true, ""});  // LeRobot's dtype mix, no tokenizer
  const auto st = guard::io::read_safetensors(dir + "/model.safetensors");
  const std::string sf = dir + "/model.safetensors";
  struct Case {
    std::string key;
    std::vector<float> values;
    std::string count;
  };
  const float nan = std::numeric_limits<float>::quiet_NaN(), inf = std::numeric_limits<float>::infinity();
  const std::vector<Case> cases = {
      {"model.vlm_with_expert.lm_expert.layers.0.self_attn.q_proj.weight", {nan, inf, -inf}, "3 non-finite values"},  // BF16
      {"model.action_in_proj.weight", {nan}, "1 non-finite value"},                                                   // F32
      {"model.vlm_with_expert.vlm.model.text_model.embed_tokens.weight", {inf, inf}, "2 non-finite values"}};
  for (const auto& c : cases) {
    auto tensors = st.tensors;
    ASSERT_TRUE(tensors.count(c.key)) << "fixture key changed: " << c.key;
    auto& t = tensors[c.key];
    for (std::size_t i = 0; i < c.values.size(); ++i) t.data[7 * i + 1] = c.values[i];
    guard::io::write_safetensors(sf, tensors, st.metadata);
    const auto e = error_of(dir);
    EXPECT_EQ(e.rfind(sf + ": tensor '" + c.key + "': " + c.count + " (NaN/Inf) of " + std::to_string(t.data.size()) +
                          "; expected finite weights", 0), 0u) << e;
    EXPECT_EQ(e.find('\n'), std::string::npos) << e;
  }
  guard::io::write_safetensors(sf, st.tensors, st.metadata);
  EXPECT_NO_THROW(load_smolvla(dir));
}

// Normaliser statistics that would divide by zero (std <= 0, max <= min) or are
// not finite are one-line errors naming the state file and the statistic's entry.
TEST(SmolvlaCheckpoint, DegenerateNormaliserStatisticsAreErrors) {
  const auto dir = tmp_dir("ckpt_norm_stats");
  const std::string state_file = dir + "/policy_preprocessor_step_5_normalizer_processor.safetensors";
  auto error_with = [&](const std::string& feature, const std::string& stat, std::size_t i, float v) {
    auto p = tiny_policy(7);
    p->normalizer().features.at(feature).stats.at(stat).at(i) = v;
    save_smolvla(*p, dir);
    return error_of(dir);
  };
  const float nan = std::numeric_limits<float>::quiet_NaN(), inf = std::numeric_limits<float>::infinity();
  EXPECT_EQ(error_with("observation.state", "std", 3, 0.0f),
            state_file + ": normalizer: observation.state.std[3] = 0, expected > 0 (MEAN_STD divides by it)");
  EXPECT_EQ(error_with("observation.state", "std", 0, -2.0f),
            state_file + ": normalizer: observation.state.std[0] = -2, expected > 0 (MEAN_STD divides by it)");
  EXPECT_EQ(error_with("observation.state", "std", 4, nan),
            state_file + ": normalizer: observation.state.std[4] = nan, expected a finite value");
  EXPECT_EQ(error_with("observation.state", "mean", 1, inf),
            state_file + ": normalizer: observation.state.mean[1] = inf, expected a finite value");
  // MIN_MAX (action: min -1 -2 -3 -4, max 1 2 3 4): max equal to or below min.
  EXPECT_EQ(error_with("action", "max", 2, -3.0f),
            state_file + ": normalizer: action.max[2] = -3 is not above action.min[2] = -3, expected max > min "
                         "(MIN_MAX divides by max - min)");
  EXPECT_EQ(error_with("action", "min", 0, 5.0f),
            state_file + ": normalizer: action.max[0] = 1 is not above action.min[0] = 5, expected max > min "
                         "(MIN_MAX divides by max - min)");
  // Statistics of another size than the feature.
  {
    auto p = tiny_policy(7);
    p->normalizer().features.at("observation.state").stats.at("mean").push_back(0.f);
    p->normalizer().features.at("observation.state").stats.at("std").push_back(1.f);
    save_smolvla(*p, dir);
    EXPECT_EQ(error_of(dir), dir + ": normaliser statistic 'observation.state.mean' has 6 values, expected 5 (the STATE "
                                   "dimension in config.json)");
  }
  auto p = tiny_policy(7);
  save_smolvla(*p, dir);
  EXPECT_NO_THROW(load_smolvla(dir));
}

// A normaliser that config.json declares (normalization_mapping MEAN_STD / MIN_MAX)
// must be there: missing or incomplete processor files are one-line errors (the
// folder used to load with no normalisation and no warning). A config that says
// IDENTITY, or a policy saved without a normaliser, loads without them.
TEST(SmolvlaCheckpoint, DeclaredNormaliserMustBePresent) {
  auto p = tiny_policy(8);
  const auto dir = tmp_dir("ckpt_norm_missing");
  save_smolvla(*p, dir);
  const std::string cf = dir + "/config.json";
  const std::string pre = dir + "/policy_preprocessor.json", post = dir + "/policy_postprocessor.json";
  // Both processor files gone.
  fs::rename(pre, pre + ".off");
  fs::rename(post, post + ".off");
  EXPECT_EQ(error_of(dir), cf + ": normalization_mapping.STATE = MEAN_STD for 'observation.state', but " + pre +
                               " and policy_postprocessor.json are missing (they name its statistics)");
  // Declared IDENTITY: loads and passes the state through.
  {
    const auto original = read_json_file(cf);
    auto j = original;
    j["normalization_mapping"]["STATE"] = "IDENTITY";
    j["normalization_mapping"]["ACTION"] = "IDENTITY";
    write_json_file(cf, j);
    auto q = load_smolvla(dir);
    EXPECT_TRUE(q->normalizer().features.empty());
    // No normalization_mapping at all: nothing is declared either.
    j.erase("normalization_mapping");
    write_json_file(cf, j);
    EXPECT_NO_THROW(load_smolvla(dir));
    write_json_file(cf, original);
  }
  fs::rename(pre + ".off", pre);
  fs::rename(post + ".off", post);
  EXPECT_NO_THROW(load_smolvla(dir));
  // The processors list no action (and the state file lacks it): the declared MIN_MAX has no statistics.
  // (LeRobot's pipelines: the normalizer is step 5 of the preprocessor, the unnormalizer step 0 of the postprocessor)
  auto drop_action = [](nlohmann::json& j, int step) { j["steps"][step]["config"]["features"].erase("action"); };
  {
    const auto pre_j = read_json_file(pre), post_j = read_json_file(post);
    auto a = pre_j, b = post_j;
    drop_action(a, 5);
    drop_action(b, 0);
    write_json_file(pre, a);
    write_json_file(post, b);
    EXPECT_EQ(error_of(dir), cf + ": normalization_mapping.ACTION = MIN_MAX for 'action', but the processor files give it "
                                  "no MIN_MAX statistics (expected a normalizer step listing it, with its state file)");
    write_json_file(pre, pre_j);
    write_json_file(post, post_j);
  }
  // The processor normalises the state with another mode than config.json declares.
  auto e = error_with_edit(dir, "config.json", [](nlohmann::json& j) { j["normalization_mapping"]["STATE"] = "MIN_MAX"; });
  EXPECT_EQ(e, cf + ": normalization_mapping.STATE = MIN_MAX for 'observation.state', but the processor files normalise "
                    "it with MEAN_STD");
  // A state file without the state's std.
  {
    const std::string sfile = dir + "/policy_preprocessor_step_5_normalizer_processor.safetensors";
    auto st = guard::io::read_safetensors(sfile);
    auto partial = st.tensors;
    partial.erase("observation.state.std");
    guard::io::write_safetensors(sfile, partial);
    EXPECT_EQ(error_of(dir), sfile + ": normalizer: feature 'observation.state' (MEAN_STD) lacks 'observation.state.std'");
    guard::io::write_safetensors(sfile, st.tensors);
  }
  // A policy saved with no normaliser declares IDENTITY and loads without statistics.
  SmolVLA bare(SmolVLAConfig::tiny(), 9);
  const auto dir2 = tmp_dir("ckpt_norm_none");
  save_smolvla(bare, dir2);
  EXPECT_EQ(read_json_file(dir2 + "/config.json")["normalization_mapping"]["STATE"], "IDENTITY");
  const auto back = load_smolvla(dir2);
  for (const auto& kv : back->normalizer().features) EXPECT_EQ(kv.second.mode, NormMode::kIdentity) << kv.first;
  const auto x = torch::tensor({{1.0f, 2.0f, 3.0f, 4.0f, 5.0f}});
  EXPECT_TRUE(torch::equal(back->normalizer().normalize("observation.state", x), x));
}

// JSON type errors inside config.json and the processor files are one line naming
// the file, the JSON path and what was expected (they surfaced as nlohmann's raw
// "[json.exception.type_error.302] type must be array, but is string").
TEST(SmolvlaCheckpoint, JsonTypeErrorsNameFileAndField) {
  auto p = tiny_policy(10);
  const auto dir = tmp_dir("ckpt_json_types");
  save_smolvla(*p, dir);
  using J = nlohmann::json;
  const std::string cf = dir + "/config.json", pre = dir + "/policy_preprocessor.json";
  struct Case {
    std::string file;
    std::function<void(J&)> edit;
    std::string expected;
  };
  const std::vector<Case> cases = {
      {"config.json", [](J& j) { j["input_features"]["observation.state"]["shape"] = "5"; },
       cf + ": input_features.observation.state.shape: expected an array of integers, found string \"5\""},
      {"config.json", [](J& j) { j["input_features"]["observation.state"]["shape"] = J::array({"5"}); },
       cf + ": input_features.observation.state.shape: expected an array of integers, found array [\"5\"]"},
      {"config.json", [](J& j) { j["input_features"]["observation.state"]["shape"] = J::array({0}); },
       cf + ": input_features.observation.state.shape[0]: expected an integer in [1, 1048576], found integer 0"},
      {"config.json", [](J& j) { j["input_features"]["observation.state"]["type"] = 3; },
       cf + ": input_features.observation.state.type: expected a string, found integer 3"},
      {"config.json", [](J& j) { j["input_features"]["observation.state"] = 5; },
       cf + ": input_features.observation.state: expected an object, found integer 5"},
      {"config.json", [](J& j) { j["input_features"] = J::array(); },
       cf + ": input_features: expected an object, found array []"},
      {"config.json", [](J& j) { j.erase("output_features"); },
       cf + ": output_features: missing, expected an object of features"},
      {"config.json", [](J& j) { j["output_features"]["action"]["shape"] = J::array({4.5}); },
       cf + ": output_features.action.shape: expected an array of integers, found array [4.5]"},
      {"config.json", [](J& j) { j["normalization_mapping"]["STATE"] = 1; },
       cf + ": normalization_mapping.STATE: expected a string, found integer 1"},
      {"config.json", [](J& j) { j["normalization_mapping"]["VISUAL"] = J::array(); },
       cf + ": normalization_mapping.VISUAL: expected a string, found array []"},
      {"config.json", [](J& j) { j["normalization_mapping"] = "MEAN_STD"; },
       cf + ": normalization_mapping: expected an object, found string \"MEAN_STD\""},
      {"config.json", [](J& j) { j["chunk_size"] = "6"; },
       cf + ": chunk_size: expected an integer in [1, 1048576], found string \"6\""},
      {"config.json", [](J& j) { j["chunk_size"] = 6.5; },
       cf + ": chunk_size: expected an integer in [1, 1048576], found number 6.5"},
      {"config.json", [](J& j) { j["num_steps"] = 0; },
       cf + ": num_steps: expected an integer in [1, 1048576], found integer 0"},
      {"config.json", [](J& j) { j["min_period"] = "small"; },
       cf + ": min_period: expected a number, found string \"small\""},
      {"config.json", [](J& j) { j = J::array({1}); }, cf + ": expected an object, found array [1]"},
      {"policy_preprocessor.json", [](J& j) { j["steps"] = J::object(); },
       pre + ": steps: expected an array, found object {}"},
      {"policy_preprocessor.json", [](J& j) { j["steps"][5] = "normalizer_processor"; },
       pre + ": steps[5]: expected an object, found string \"normalizer_processor\""},
      {"policy_preprocessor.json", [](J& j) { j["steps"][5]["registry_name"] = 2; },
       pre + ": steps[5].registry_name: expected a string, found integer 2"},
      {"policy_preprocessor.json", [](J& j) { j["steps"][5]["config"]["norm_map"]["STATE"] = 2; },
       pre + ": steps[5].config.norm_map.STATE: expected a string, found integer 2"},
      {"policy_preprocessor.json", [](J& j) { j["steps"][5]["config"]["norm_map"]["STATE"] = "Z_SCORE"; },
       pre + ": steps[5].config.norm_map.STATE: normalization mode 'Z_SCORE', expected IDENTITY, MEAN_STD, MIN_MAX or "
             "QUANTILES"},
      {"policy_preprocessor.json", [](J& j) { j["steps"][5]["config"]["features"] = J::array({1}); },
       pre + ": steps[5].config.features: expected an object, found array [1]"},
      {"policy_preprocessor.json", [](J& j) { j["steps"][5]["config"]["features"]["action"]["type"] = J::object(); },
       pre + ": steps[5].config.features.action.type: expected a string, found object {}"},
      {"policy_preprocessor.json", [](J& j) { j["steps"][5]["config"]["eps"] = "1e-8"; },
       pre + ": steps[5].config.eps: expected a number, found string \"1e-8\""},
      {"policy_preprocessor.json", [](J& j) { j["steps"][5]["config"]["eps"] = -1; },
       pre + ": steps[5].config.eps: expected a finite number >= 0, found integer -1"},
      {"policy_preprocessor.json", [](J& j) { j["steps"][5]["state_file"] = 3; },
       pre + ": steps[5].state_file: expected a string, found integer 3"},
      {"policy_preprocessor.json", [](J& j) { j["steps"][5].erase("state_file"); },
       pre + ": steps[5].state_file: missing, expected the name of the statistics file"},
  };
  for (const auto& c : cases) {
    const auto e = error_with_edit(dir, c.file, c.edit);
    EXPECT_EQ(e, c.expected);
    EXPECT_EQ(e.find("json.exception"), std::string::npos) << e;
    EXPECT_EQ(e.find('\n'), std::string::npos) << e;
  }
  EXPECT_NO_THROW(load_smolvla(dir));
}

// A FIFO or a directory in place of model.safetensors or config.json (or a
// processor file) is refused before open(): a FIFO used to hang the load.
TEST(SmolvlaCheckpoint, NonRegularFilesAreRefused) {
  auto p = tiny_policy(11);
  const auto dir = tmp_dir("ckpt_nonregular");
  save_smolvla(*p, dir);
  for (const std::string name : {"model.safetensors", "config.json", "policy_preprocessor.json",
                                 "policy_postprocessor_step_0_unnormalizer_processor.safetensors"}) {
    const std::string path = dir + "/" + name;
    fs::rename(path, path + ".off");
    ASSERT_EQ(::mkfifo(path.c_str(), 0600), 0) << path;
    EXPECT_EQ(guard_test::error_without_hanging(path, [&] { load_smolvla(dir); }),
              path + ": expected a regular file, found a FIFO");
    fs::remove(path);
    fs::create_directory(path);
    EXPECT_EQ(error_of(dir), path + ": expected a regular file, found a directory");
    fs::remove(path);
    fs::rename(path + ".off", path);
  }
  EXPECT_NO_THROW(load_smolvla(dir));
}

// The shipped policy passes every load-time check (finite weights, positive
// statistics, declared normaliser present) and keeps its MEAN_STD normaliser.
TEST(SmolvlaCheckpoint, ShippedPolicyLoads) {
  const std::string dir = std::string(GUARD_SOURCE_DIR) + "/assets/policy/smolvla_tabletop_small";
  if (!fs::exists(dir + "/model.safetensors")) GTEST_SKIP() << "no shipped policy at " << dir;
  std::unique_ptr<SmolVLA> q;
  ASSERT_NO_THROW(q = load_smolvla(dir));
  const auto& n = q->normalizer().features;
  ASSERT_TRUE(n.count("observation.state") && n.count("action"));
  EXPECT_EQ(n.at("observation.state").mode, NormMode::kMeanStd);
  EXPECT_EQ(n.at("action").mode, NormMode::kMeanStd);
  EXPECT_EQ(n.at("observation.state").stats.at("std").size(), static_cast<std::size_t>(q->config().state_dim));
  const auto tok = Tokenizer::from_file(dir + "/tokenizer.json");
  EXPECT_FALSE(tok.encode("pick up the cube").empty());
}

// The torch-free readers (checkpoint_config.h) give what load_smolvla uses: the
// same config and the same normaliser statistics.
TEST(SmolvlaCheckpoint, TorchFreeReadersMatchTheLoader) {
  auto p = tiny_policy(12);
  const auto dir = tmp_dir("ckpt_torch_free");
  save_smolvla(*p, dir);
  const SmolVLAConfig c = read_smolvla_config(dir);
  const NormalizerStats stats = read_normalizer_stats(dir, c);
  const auto q = load_smolvla(dir);
  EXPECT_EQ(c.prefix.vision.width, q->config().prefix.vision.width);
  EXPECT_EQ(c.expert.n_layers, q->config().expert.n_layers);
  EXPECT_EQ(c.state_dim, q->config().state_dim);
  EXPECT_EQ(stats.flat(), q->normalizer().flat());
  EXPECT_EQ(stats.flat(), p->normalizer().flat());
  EXPECT_EQ(stats.eps, q->normalizer().eps);
  ASSERT_EQ(stats.features.size(), q->normalizer().features.size());
  for (const auto& kv : stats.features) EXPECT_EQ(kv.second.mode, q->normalizer().features.at(kv.first).mode) << kv.first;
  EXPECT_TRUE(stats.problems().empty());
}

// fuzz_lerobot_config's findings (reproducers in fuzz/regressions/fuzz_lerobot_config/):
//  1. a bad normalisation mode name in config.json or a processor file escaped
//     as std::invalid_argument (parse_norm_mode's type), not the documented
//     std::runtime_error;
//  2. position_embedding rows near 2^63 (shape [2^63-1, 0], a few header bytes)
//     overflowed int64 when the square root was squared back (UBSan);
//  3. sizes read from tensor shapes had no upper bound: fc1 rows of 2^40 with a
//     zero beside them gave an accepted config with vision.mlp_dim = 2^40, and
//     SmolVLA's constructor would then have allocated 2^40 x width floats.
TEST(SmolvlaCheckpoint, FuzzFindingsAreOneLineRuntimeErrors) {
  auto p = tiny_policy(13);
  const auto dir = tmp_dir("ckpt_fuzz_findings");
  save_smolvla(*p, dir);
  const std::string cf = dir + "/config.json", pre = dir + "/policy_preprocessor.json";
  auto runtime_error_of = [&](const std::function<void()>& f) -> std::string {
    try {
      f();
    } catch (const std::runtime_error& e) {
      return e.what();
    } catch (const std::exception& e) {
      ADD_FAILURE() << "not a std::runtime_error: " << e.what();
      return e.what();
    }
    ADD_FAILURE() << "no error";
    return "";
  };
  // 1. mode names
  {
    const auto original = read_json_file(cf);
    auto j = original;
    j["normalization_mapping"]["STATE"] = "Z_SCORE";
    write_json_file(cf, j);
    const std::string expected = cf + ": normalization_mapping.STATE: normalization mode 'Z_SCORE', expected IDENTITY, "
                                      "MEAN_STD, MIN_MAX or QUANTILES";
    EXPECT_EQ(runtime_error_of([&] { read_smolvla_config(dir); }), expected);
    EXPECT_EQ(runtime_error_of([&] { load_smolvla(dir); }), expected);
    write_json_file(cf, original);
  }
  {
    const auto original = read_json_file(pre);
    auto j = original;
    j["steps"][5]["config"]["norm_map"]["ACTION"] = "Z_SCORE";
    write_json_file(pre, j);
    const SmolVLAConfig c = read_smolvla_config(dir);
    const std::string expected = pre + ": steps[5].config.norm_map.ACTION: normalization mode 'Z_SCORE', expected "
                                       "IDENTITY, MEAN_STD, MIN_MAX or QUANTILES";
    EXPECT_EQ(runtime_error_of([&] { read_normalizer_stats(dir, c); }), expected);
    EXPECT_EQ(runtime_error_of([&] { load_smolvla(dir); }), expected);
    write_json_file(pre, original);
  }
  // 2. and 3. extents declared with a zero beside them
  const std::string sf = dir + "/model.safetensors";
  const auto st = guard::io::read_safetensors(sf);
  const std::string vlm = "model.vlm_with_expert.vlm.model.";
  const struct {
    std::string key;
    std::vector<std::int64_t> shape;
    std::string expected;
  } cases[] = {
      {vlm + "vision_model.embeddings.position_embedding.weight", {std::numeric_limits<std::int64_t>::max(), 0},
       "has 9223372036854775807 rows, expected a square number of patches in [1, 2^40]"},
      {vlm + "vision_model.embeddings.position_embedding.weight", {std::int64_t{1} << 40, 0},
       "gives an image side of 1048576 patches x patch size 8 = 8388608 pixels, expected at most 2^20"},
      {vlm + "vision_model.encoder.layers.0.mlp.fc1.weight", {std::int64_t{1} << 40, 0},
       "has 1099511627776 along axis 0, expected at most 2^20 = 1048576"},
      {vlm + "text_model.layers.0.mlp.gate_proj.weight", {std::int64_t{1} << 21, 0},
       "has 2097152 along axis 0, expected at most 2^20"},
      {"model.vlm_with_expert.lm_expert.layers.0.self_attn.q_proj.weight", {std::int64_t{1} << 30, 0},
       "has 1073741824 rows, expected at most 2^20"},
  };
  for (const auto& k : cases) {
    auto tensors = st.tensors;
    ASSERT_TRUE(tensors.count(k.key)) << "fixture key changed: " << k.key;
    tensors[k.key] = {"F32", k.shape, {}};
    guard::io::write_safetensors(sf, tensors, st.metadata);
    const auto e = runtime_error_of([&] { read_smolvla_config(dir); });
    EXPECT_NE(e.find(sf + ": tensor '" + k.key + "'"), std::string::npos) << e;
    EXPECT_NE(e.find(k.expected), std::string::npos) << e;
    EXPECT_EQ(e.find('\n'), std::string::npos) << e;
    EXPECT_EQ(runtime_error_of([&] { load_smolvla(dir); }), e);
  }
  guard::io::write_safetensors(sf, st.tensors, st.metadata);
  EXPECT_NO_THROW(load_smolvla(dir));
}
