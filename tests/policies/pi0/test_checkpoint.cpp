// Pi0 LeRobot folders: config.json and tensor shapes give the config; save ->
// load is exact (weights, normaliser, outputs) for every key variant LeRobot's
// files come in; mismatches are one-line errors naming the key and shapes.
#include <gtest/gtest.h>
#include <torch/torch.h>

#include <cstdio>
#include <filesystem>
#include <functional>
#include <fstream>
#include <nlohmann/json.hpp>

#include "guard/io/safetensors.h"
#include "guard/policies/pi0/checkpoint.h"
#include "guard/policies/pi0/flops.h"
#include "guard/policies/tensor_io.h"
#include "policies/pi0/fixtures.h"

using namespace guard;
using namespace guard::pi0;
using pi0_test::max_abs_diff;

namespace {

std::string error_of(const std::function<void()>& f) {
  try {
    f();
  } catch (const std::exception& e) {
    return e.what();
  }
  return "";
}

bool contains(const std::string& s, const std::string& part) { return s.find(part) != std::string::npos; }

}  // namespace

TEST(Pi0Checkpoint, ConfigComesFromConfigJsonAndShapes) {
  auto c = Pi0Config::tiny();
  c.num_steps = 7;
  const auto dir = pi0_test::tmp_dir("ckpt_config");
  write_random_pi0(dir, c, 41);
  const Pi0Config r = read_pi0_config(dir);
  EXPECT_EQ(r.vision.image_size, c.vision.image_size);
  EXPECT_EQ(r.vision.patch_size, c.vision.patch_size);
  EXPECT_EQ(r.vision.width, c.vision.width);
  EXPECT_EQ(r.vision.n_layers, c.vision.n_layers);
  EXPECT_EQ(r.vision.n_heads, c.vision.n_heads);
  EXPECT_EQ(r.vision.mlp_dim, c.vision.mlp_dim);
  for (auto pair : {std::make_pair(r.text, c.text), std::make_pair(r.expert, c.expert)}) {
    EXPECT_EQ(pair.first.width, pair.second.width);
    EXPECT_EQ(pair.first.n_layers, pair.second.n_layers);
    EXPECT_EQ(pair.first.n_heads, pair.second.n_heads);
    EXPECT_EQ(pair.first.n_kv_heads, pair.second.n_kv_heads);
    EXPECT_EQ(pair.first.head_dim, pair.second.head_dim);
    EXPECT_EQ(pair.first.mlp_dim, pair.second.mlp_dim);
  }
  EXPECT_EQ(r.vocab_size, c.vocab_size);
  EXPECT_EQ(r.camera_keys, c.camera_keys);
  EXPECT_EQ(r.state_dim, c.state_dim);
  EXPECT_EQ(r.action_dim, c.action_dim);
  EXPECT_EQ(r.max_state_dim, c.max_state_dim);
  EXPECT_EQ(r.max_action_dim, c.max_action_dim);
  EXPECT_EQ(r.chunk_size, c.chunk_size);
  EXPECT_EQ(r.num_steps, 7);
  EXPECT_EQ(r.tokenizer_max_length, c.tokenizer_max_length);
}

TEST(Pi0Checkpoint, EveryKeyVariantRoundTripsExactly) {
  const auto c = Pi0Config::tiny();
  std::vector<Pi0SaveOptions> variants(4);
  variants[1].model_prefix = false;
  variants[2].legacy_time_mlp_names = true;
  variants[3].tied_embedding = true;
  for (std::size_t i = 0; i < variants.size(); ++i) {
    const auto dir = pi0_test::tmp_dir("ckpt_variant_" + std::to_string(i));
    auto p = write_random_pi0(dir, c, 42, variants[i]);
    Pi0LoadReport report;
    auto q = load_pi0(dir, &report);
    EXPECT_TRUE(report.unused_keys.empty()) << i;
    EXPECT_EQ(report.embed_from_lm_head, variants[i].tied_embedding) << i;
    auto pp = p->named_parameters(), qp = q->named_parameters();
    ASSERT_EQ(pp.size(), qp.size());
    for (std::size_t k = 0; k < pp.size(); ++k) {
      EXPECT_EQ(pp[k].first, qp[k].first);
      EXPECT_TRUE(torch::equal(pp[k].second, qp[k].second)) << pp[k].first;
    }
    // normaliser statistics and the unnormalised actions come back exactly
    auto chunk = gaussian_noise({1, c.chunk_size, c.max_action_dim}, 43);
    EXPECT_TRUE(torch::equal(p->unnormalize_actions(chunk), q->unnormalize_actions(chunk))) << i;
    auto raw = gaussian_noise({1, c.state_dim}, 44);
    EXPECT_TRUE(torch::equal(p->normalize_state(raw), q->normalize_state(raw))) << i;
    EXPECT_FALSE(torch::equal(q->normalize_state(raw).narrow(1, 0, c.state_dim), raw));  // not identity
  }
}

TEST(Pi0Checkpoint, MismatchesAreOneLineErrorsNamingKeyAndShapes) {
  const auto c = Pi0Config::tiny();
  const auto dir = pi0_test::tmp_dir("ckpt_errors");
  write_random_pi0(dir, c, 45);
  const std::string sf = dir + "/model.safetensors";
  const auto st = io::read_safetensors(sf);
  auto rewrite = [&](const std::function<void(std::map<std::string, io::StTensor>&)>& edit) {
    auto t = st.tensors;
    edit(t);
    io::write_safetensors(sf, t, st.metadata);
  };
  // a mis-shaped expert weight
  const std::string k = "model.paligemma_with_expert.gemma_expert.model.layers.1.mlp.up_proj.weight";
  rewrite([&](auto& t) { t[k] = io::StTensor{"F32", {41, 24}, std::vector<float>(41 * 24, 0.f)}; });
  std::string e = error_of([&] { load_pi0(dir); });
  EXPECT_TRUE(contains(e, k) && contains(e, "[41, 24]") && contains(e, "[40, 24]")) << e;
  EXPECT_EQ(e.find('\n'), std::string::npos);
  // a missing head
  rewrite([&](auto& t) { t.erase("model.action_out_proj.bias"); });
  e = error_of([&] { load_pi0(dir); });
  EXPECT_TRUE(contains(e, "missing tensor 'model.action_out_proj.bias'") && contains(e, "[6]")) << e;
  // neither embed_tokens nor lm_head
  rewrite([&](auto& t) { t.erase("model.paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight"); });
  e = error_of([&] { load_pi0(dir); });
  EXPECT_TRUE(contains(e, "embed_tokens") && contains(e, "lm_head")) << e;
  // an unused key is reported, not an error
  rewrite([&](auto& t) { t["paligemma_with_expert.gemma_expert.lm_head.weight"] = io::StTensor{"F32", {2, 2}, {1, 2, 3, 4}}; });
  Pi0LoadReport report;
  load_pi0(dir, &report);
  ASSERT_EQ(report.unused_keys.size(), 1u);
  EXPECT_EQ(report.unused_keys[0], "model.paligemma_with_expert.gemma_expert.lm_head.weight");
  // a SmolVLA folder is refused by type
  {
    std::ifstream f(dir + "/config.json");
    auto j = nlohmann::json::parse(f);
    j["type"] = "smolvla";
    std::ofstream(dir + "/config.json") << j.dump();
  }
  e = error_of([&] { read_pi0_config(dir); });
  EXPECT_TRUE(contains(e, "config.json") && contains(e, "\"smolvla\"") && contains(e, "expected \"pi0\"")) << e;
}

TEST(Pi0Checkpoint, NoTokenizerNamesTheHubRepo) {
  const auto dir = pi0_test::tmp_dir("ckpt_notok");
  write_random_pi0(dir, Pi0Config::tiny(), 46);
  const std::string e = error_of([&] { find_pi0_tokenizer(dir); });
  EXPECT_TRUE(contains(e, "tokenizer.model") && contains(e, kPaligemmaTokenizerName)) << e;
}

// guard inspect on a Pi0 folder: the config from shapes, the cache layout without a state
// position (the state is in the suffix), the FLOPs of the folder's config.
TEST(Pi0Checkpoint, GuardInspectDescribesAPi0Folder) {
  const auto c = Pi0Config::tiny();
  const auto dir = pi0_test::tmp_dir("ckpt_inspect");
  write_random_pi0(dir, c, 47);
  const std::string cmd = std::string(GUARD_CLI_PATH) + " inspect " + dir + " --json";
  FILE* pipe = popen(cmd.c_str(), "r");
  ASSERT_NE(pipe, nullptr);
  std::string text;
  char buf[4096];
  while (std::size_t n = std::fread(buf, 1, sizeof(buf), pipe)) text.append(buf, n);
  ASSERT_EQ(pclose(pipe), 0) << cmd << "\n" << text;
  const auto j = nlohmann::json::parse(text);
  EXPECT_EQ(j["type"], "pi0");
  EXPECT_EQ(j["parameters"].get<std::int64_t>(), pi0_parameter_count(c).total());
  EXPECT_EQ(j["text"]["kv_heads"].get<std::int64_t>(), c.text.n_kv_heads);
  EXPECT_EQ(j["expert"]["width"].get<std::int64_t>(), c.expert.width);
  EXPECT_EQ(j["cache"]["positions"].get<std::int64_t>(), c.prefix_positions());
  const auto& layout = j["cache"]["layout"];
  ASSERT_EQ(layout.size(), 3u);  // two cameras and the language block; no state position
  EXPECT_EQ(layout[1]["feature"], c.camera_keys[1]);
  EXPECT_EQ(layout[1]["begin"].get<std::int64_t>(), c.vision.n_patches());
  EXPECT_EQ(layout[2]["kind"], "language");
  EXPECT_EQ(layout[2]["end"].get<std::int64_t>(), c.prefix_positions());
  EXPECT_DOUBLE_EQ(j["flops"]["generation"].get<double>(), pi0_flops(c).generation());
}
