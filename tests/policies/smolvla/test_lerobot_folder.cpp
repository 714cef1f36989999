// A LeRobot SmolVLA folder loads as LeRobot loads it (issue 27): cameras in the
// file's order, "\n" appended only when missing, settings this implementation
// does not implement refused by name, the tokenizer found in DIR/tokenizer/
// (or what is missing said exactly), the saved processor pipelines in
// LeRobot's layout, and actions compared with a bf16 expert under a stated
// tolerance.
#include <gtest/gtest.h>
#include <nlohmann/json.hpp>
#include <torch/torch.h>

#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <functional>
#include <set>

#include "guard/io/safetensors.h"
#include "guard/policies/smolvla/checkpoint.h"
#include "guard/policies/smolvla/tokenizer.h"
#include "guard/policies/tensor_io.h"
#include "guard_test_config.h"
#include "policies/smolvla/fixtures.h"

using namespace guard::smolvla;
namespace fs = std::filesystem;
using J = nlohmann::json;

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

J read_json(const std::string& path) {
  std::ifstream f(path);
  return J::parse(f);
}
std::string read_text(const std::string& path) {
  std::ifstream f(path);
  return std::string((std::istreambuf_iterator<char>(f)), {});
}

std::string load_error(const std::string& dir) {
  try {
    load_smolvla(dir);
  } catch (const std::exception& e) {
    return e.what();
  }
  return "";
}

// The error of loading dir after edit(j) on config.json (restored afterwards).
std::string config_error(const std::string& dir, const std::function<void(J&)>& edit) {
  const std::string path = dir + "/config.json";
  const std::string original = read_text(path);
  J j = J::parse(original);
  edit(j);
  std::ofstream(path) << j.dump(2);
  const auto e = load_error(dir);
  std::ofstream(path) << original;
  return e;
}

std::string tokenizer_error(const std::string& dir) {
  try {
    find_tokenizer_file(dir);
  } catch (const std::exception& e) {
    return e.what();
  }
  return "";
}

}  // namespace

// config.json written by hand with its cameras in non-alphabetical order (wrist before
// front; nlohmann::json would sort them): the camera blocks of the prefix follow the file.
TEST(LerobotFolder, CameraBlocksFollowTheFilesOrder) {
  const auto dir = tmp_dir("lerobot_camera_order");
  save_smolvla(*tiny_policy(1), dir);
  const std::string config = R"({
  "type": "smolvla",
  "n_obs_steps": 1,
  "input_features": {
    "observation.images.wrist": {"type": "VISUAL", "shape": [3, 32, 32]},
    "observation.state": {"type": "STATE", "shape": [5]},
    "observation.images.front": {"type": "VISUAL", "shape": [3, 32, 32]}
  },
  "output_features": {"action": {"type": "ACTION", "shape": [4]}},
  "normalization_mapping": {"VISUAL": "IDENTITY", "STATE": "MEAN_STD", "ACTION": "MIN_MAX"},
  "chunk_size": 6, "n_action_steps": 6, "max_state_dim": 8, "max_action_dim": 8,
  "resize_imgs_with_padding": [32, 32], "tokenizer_max_length": 8, "num_steps": 10,
  "vlm_model_name": "HuggingFaceTB/SmolVLM2-500M-Video-Instruct", "num_vlm_layers": 4,
  "self_attn_every_n_layers": 2, "attention_mode": "cross_attn", "add_image_special_tokens": false
})";
  std::ofstream(dir + "/config.json") << config;
  const auto q = load_smolvla(dir);
  const auto& c = q->config();
  ASSERT_EQ(c.camera_keys, (std::vector<std::string>{"observation.images.wrist", "observation.images.front"}));
  // the prefix layout: wrist's 4 tokens first, then front's, then language and state
  const auto layout = prefix_layout(c);
  ASSERT_EQ(layout.size(), 4u);
  EXPECT_EQ(layout[0].kind, "visual");
  EXPECT_EQ(layout[0].feature, "observation.images.wrist");
  EXPECT_EQ(layout[0].begin, 0);
  EXPECT_EQ(layout[0].end, 4);
  EXPECT_EQ(layout[1].feature, "observation.images.front");
  EXPECT_EQ(layout[1].begin, 4);
  EXPECT_EQ(layout[1].end, 8);
  EXPECT_EQ(layout[2].kind, "language");
  EXPECT_EQ(layout[2].end, 16);
  EXPECT_EQ(layout[3].feature, "observation.state");
  // and the cache: layer-0 keys of block 0 depend on image slot 0 (the wrist camera) only
  auto in = smolvla_test::tiny_inputs(c, 1, 3, 5);
  const auto k0 = q->encode(in).cache.keys[0].clone();
  auto other_front = in;
  other_front.images = in.images.clone();
  other_front.images.index_put_({0, 1}, torch::tanh(guard::gaussian_noise({3, 32, 32}, 9)));
  const auto k1 = q->encode(other_front).cache.keys[0];
  using torch::indexing::Slice;
  EXPECT_TRUE(torch::equal(k0.index({Slice(), Slice(), Slice(0, 4)}), k1.index({Slice(), Slice(), Slice(0, 4)})));
  EXPECT_FALSE(torch::allclose(k0.index({Slice(), Slice(), Slice(4, 8)}), k1.index({Slice(), Slice(), Slice(4, 8)})));
  // saved again, the file keeps wrist before front, and loads back the same way
  const auto dir2 = tmp_dir("lerobot_camera_order_saved");
  save_smolvla(*q, dir2);
  const std::string text = read_text(dir2 + "/config.json");
  ASSERT_NE(text.find("observation.images.front"), std::string::npos);
  EXPECT_LT(text.find("observation.images.wrist"), text.find("observation.images.front"));
  EXPECT_EQ(load_smolvla(dir2)->config().camera_keys, c.camera_keys);
}

// LeRobot's smolvla_new_line_processor: "\n" only when the task does not end with one.
TEST(LerobotFolder, NewlineOnlyWhenMissing) {
  const auto tok = Tokenizer::build_word_level({"pick the cube"});
  const auto nl = tok.token_to_id("\n");
  ASSERT_GE(nl, 0);
  const auto a = tok.encode_task("pick the cube", 8);
  const auto b = tok.encode_task("pick the cube\n", 8);
  EXPECT_EQ(a.ids, b.ids);
  EXPECT_EQ(a.mask, b.mask);
  EXPECT_EQ(std::count(a.ids.begin(), a.ids.end(), nl), 1);
  EXPECT_EQ(a.ids[3], nl);
  EXPECT_EQ(std::count(a.mask.begin(), a.mask.end(), true), 4);
  // a task that already ends with "\n\n" keeps both; no append at all when asked for none
  const auto c = tok.encode_task("pick the cube\n\n", 8);
  EXPECT_EQ(std::count(c.ids.begin(), c.ids.begin() + 5, nl), 2);
  EXPECT_EQ(std::count(c.mask.begin(), c.mask.end(), true), 5);
  const auto d = tok.encode_task("pick the cube", 8, false);
  EXPECT_EQ(std::count(d.mask.begin(), d.mask.end(), true), 3);
}

// LeRobot settings the C++ does not implement are refused by name: file, field, expected value.
TEST(LerobotFolder, UnimplementedSettingsAreRefusedByName) {
  const auto dir = tmp_dir("lerobot_refused");
  save_smolvla(*tiny_policy(2), dir);
  const std::string cf = dir + "/config.json";
  struct Case {
    std::function<void(J&)> edit;
    std::string expected;
  };
  const std::vector<Case> cases = {
      {[](J& j) { j["add_image_special_tokens"] = true; },
       cf + ": add_image_special_tokens: expected false (GUARD's SmolVLA puts no special tokens around the image "
            "features), found boolean true"},
      {[](J& j) { j["add_image_special_tokens"] = "yes"; },
       cf + ": add_image_special_tokens: expected true or false, found string \"yes\""},
      {[](J& j) { j["adapt_to_pi_aloha"] = true; },
       cf + ": adapt_to_pi_aloha: expected false (the Aloha joint/gripper space conversion is not implemented), found "
            "boolean true"},
      {[](J& j) { j["use_delta_joint_actions_aloha"] = true; },
       cf + ": use_delta_joint_actions_aloha: expected false (delta joint actions are not implemented), found boolean "
            "true"},
      {[](J& j) { j["resize_imgs_with_padding"] = {512, 512}; },
       cf + ": resize_imgs_with_padding: expected [32, 32] (the vision tower's input side, from model.safetensors' "
            "position_embedding), found array [512,512]"},
      {[](J& j) { j["resize_imgs_with_padding"] = {32, 48}; },
       cf + ": resize_imgs_with_padding: expected [32, 32] (the vision tower's input side, from model.safetensors' "
            "position_embedding), found array [32,48]"},
      {[](J& j) { j["vlm_model_name"] = "HuggingFaceTB/SmolVLM2-2.2B-Instruct"; },
       cf + ": vlm_model_name: expected \"HuggingFaceTB/SmolVLM2-500M-Video-Instruct\" (the VLM this implementation "
            "follows), found string \"HuggingFaceTB/SmolVLM2-2.2B-Instruct\""},
      {[](J& j) { j["empty_cameras"] = 1; },
       cf + ": empty_cameras: expected 0 (cameras are the VISUAL input_features; empty cameras are not added), found "
            "integer 1"},
      {[](J& j) { j["attention_mode"] = "self_attn"; },
       cf + ": attention_mode: expected \"cross_attn\" (the only attention mode implemented), found string \"self_attn\""},
      {[](J& j) { j["pad_language_to"] = "left"; },
       cf + ": pad_language_to: expected \"max_length\" or \"longest\", found string \"left\""},
  };
  for (const auto& c : cases) {
    const auto e = config_error(dir, c.edit);
    EXPECT_EQ(e, c.expected);
    EXPECT_EQ(e.find('\n'), std::string::npos) << e;
  }
  // LeRobot's defaults (and a resize of null, absent fields) load
  EXPECT_EQ(config_error(dir,
                         [](J& j) {
                           j["add_image_special_tokens"] = false;
                           j["adapt_to_pi_aloha"] = false;
                           j["resize_imgs_with_padding"] = nullptr;
                           j["pad_language_to"] = "longest";
                           j.erase("vlm_model_name");
                           j.erase("empty_cameras");
                         }),
            "");
}

// Newer LeRobot ships the tokenizer in DIR/tokenizer/ (tokenizer_name "tokenizer"); older
// folders name a hub repo and ship none: the error says what is missing and where it goes.
TEST(LerobotFolder, TokenizerInTheFolderOrWhatIsMissing) {
  const auto tok = Tokenizer::build_word_level({"open the drawer"});
  const auto dir = tmp_dir("lerobot_tokenizer");
  SaveOptions with;
  with.tokenizer_json = tok.to_json();
  save_smolvla(*tiny_policy(3), dir, with);
  const J pre = read_json(dir + "/policy_preprocessor.json");
  EXPECT_EQ(pre["steps"][3]["registry_name"], "tokenizer_processor");
  EXPECT_EQ(pre["steps"][3]["config"]["tokenizer_name"], "tokenizer");
  EXPECT_FALSE(fs::exists(dir + "/tokenizer.json"));
  EXPECT_EQ(find_tokenizer_file(dir), dir + "/tokenizer/tokenizer.json");
  EXPECT_EQ(Tokenizer::from_file(find_tokenizer_file(dir)).encode("open the drawer"), tok.encode("open the drawer"));

  // an older folder: the tokenizer step names the hub repo, nothing shipped
  const auto old = tmp_dir("lerobot_tokenizer_hub");
  save_smolvla(*tiny_policy(3), old);
  EXPECT_EQ(read_json(old + "/policy_preprocessor.json")["steps"][3]["config"]["tokenizer_name"], kSmolVlmName);
  const std::string expected_head = old + ": no tokenizer: expected " + old + "/tokenizer/tokenizer.json (newer LeRobot saves "
                                    "it there, tokenizer_name \"tokenizer\") or " + old + "/tokenizer.json; ";
  EXPECT_EQ(tokenizer_error(old), expected_head + old + "/policy_preprocessor.json: steps[3].config.tokenizer_name = "
                                      "\"HuggingFaceTB/SmolVLM2-500M-Video-Instruct\" is a Hugging Face repo this folder "
                                      "does not ship (copy that repo's tokenizer.json into " + old + "/tokenizer/)");
  // no processor files at all (the oldest layout): config.json's vlm_model_name is named
  fs::rename(old + "/policy_preprocessor.json", old + "/pre.off");
  EXPECT_EQ(tokenizer_error(old), expected_head + old + "/config.json: vlm_model_name = "
                                      "\"HuggingFaceTB/SmolVLM2-500M-Video-Instruct\" is a Hugging Face repo this folder "
                                      "does not ship (copy that repo's tokenizer.json into " + old + "/tokenizer/)");
  fs::rename(old + "/pre.off", old + "/policy_preprocessor.json");
  // a tokenizer_name folder that is not there, or without its file
  {
    J j = read_json(old + "/policy_preprocessor.json");
    j["steps"][3]["config"]["tokenizer_name"] = "tokenizer";
    std::ofstream(old + "/policy_preprocessor.json") << j.dump(2);
    EXPECT_EQ(tokenizer_error(old), expected_head + old + "/policy_preprocessor.json: steps[3].config.tokenizer_name = "
                                        "\"tokenizer\" names the folder " + old + "/tokenizer, which does not exist");
    fs::create_directories(old + "/tokenizer");
    EXPECT_EQ(tokenizer_error(old), expected_head + old + "/policy_preprocessor.json: steps[3].config.tokenizer_name = "
                                        "\"tokenizer\" names the folder " + old + "/tokenizer, which holds no tokenizer.json");
  }
  // guard train-policy's layout (DIR/tokenizer.json) is found too
  std::ofstream(old + "/tokenizer.json") << tok.to_json();
  EXPECT_EQ(find_tokenizer_file(old), old + "/tokenizer.json");
  // and a tokenizer_name that is a local folder elsewhere (an absolute path) is read from there
  {
    J j = read_json(old + "/policy_preprocessor.json");
    j["steps"][3]["config"]["tokenizer_name"] = dir + "/tokenizer";
    std::ofstream(old + "/policy_preprocessor.json") << j.dump(2);
    EXPECT_EQ(find_tokenizer_file(old), dir + "/tokenizer/tokenizer.json");
  }
}

// save_smolvla writes LeRobot's SmolVLA pipelines step for step, and reads them back.
TEST(LerobotFolder, SavedPipelinesAreLerobots) {
  const auto dir = tmp_dir("lerobot_pipeline");
  auto p = tiny_policy(4);
  save_smolvla(*p, dir);
  const J pre = read_json(dir + "/policy_preprocessor.json");
  EXPECT_EQ(pre["name"], "policy_preprocessor");
  std::vector<std::string> names;
  for (const auto& s : pre["steps"]) names.push_back(s["registry_name"]);
  EXPECT_EQ(names, (std::vector<std::string>{"rename_observations_processor", "to_batch_processor",
                                             "smolvla_new_line_processor", "tokenizer_processor", "device_processor",
                                             "normalizer_processor"}));
  EXPECT_EQ(pre["steps"][0]["config"]["rename_map"], J::object());
  const auto& tc = pre["steps"][3]["config"];
  EXPECT_EQ(tc["max_length"], 8);
  EXPECT_EQ(tc["padding"], "max_length");
  EXPECT_EQ(tc["padding_side"], "right");
  EXPECT_EQ(tc["task_key"], "task");
  EXPECT_EQ(tc["truncation"], true);
  EXPECT_EQ(pre["steps"][4]["config"]["device"], "cpu");
  const auto& norm = pre["steps"][5];
  EXPECT_EQ(norm["state_file"], "policy_preprocessor_step_5_normalizer_processor.safetensors");
  std::set<std::string> pre_features;
  for (const auto& f : norm["config"]["features"].items()) pre_features.insert(f.key());
  EXPECT_EQ(pre_features, (std::set<std::string>{"observation.images.camera1", "observation.images.camera2",
                                                 "observation.state", "action"}));
  EXPECT_EQ(norm["config"]["norm_map"]["STATE"], "MEAN_STD");
  EXPECT_EQ(norm["config"]["norm_map"]["ACTION"], "MIN_MAX");
  const auto st = guard::io::read_safetensors(dir + "/" + norm["state_file"].get<std::string>());
  EXPECT_EQ(st.tensors.at("observation.state.std").data, (std::vector<float>{1, 2, 3, 4, 5}));
  EXPECT_EQ(st.tensors.at("action.max").data, (std::vector<float>{1, 2, 3, 4}));

  const J post = read_json(dir + "/policy_postprocessor.json");
  EXPECT_EQ(post["steps"].size(), 2u);
  EXPECT_EQ(post["steps"][0]["registry_name"], "unnormalizer_processor");
  EXPECT_EQ(post["steps"][0]["state_file"], "policy_postprocessor_step_0_unnormalizer_processor.safetensors");
  EXPECT_EQ(post["steps"][0]["config"]["features"].size(), 1u);
  EXPECT_TRUE(post["steps"][0]["config"]["features"].contains("action"));
  EXPECT_EQ(post["steps"][1]["registry_name"], "device_processor");
  const J cfg = read_json(dir + "/config.json");
  EXPECT_EQ(cfg["vlm_model_name"], kSmolVlmName);
  EXPECT_EQ(cfg["resize_imgs_with_padding"], J::array({32, 32}));
  // the loader reads the statistics back
  const auto q = load_smolvla(dir);
  EXPECT_EQ(q->normalizer().flat(), p->normalizer().flat());
}

// LeRobot runs the expert in bf16. Our float32 chunk against the independent reference
// with its expert in bf16 (scripts/reference/smolvla_reference.py --expert-bf16): the
// stated tolerance for comparisons with LeRobot's actions is kBf16ActionTolerance times
// (1 + max |chunk|), against 2e-4 for float32 on both sides (test_checkpoint.cpp).
TEST(LerobotFolder, Bf16ExpertAgreesWithinTheStatedTolerance) {
  constexpr double kBf16ActionTolerance = 1e-2;
  auto p = tiny_policy(5);
  const auto dir = tmp_dir("lerobot_bf16");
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
  const std::string script = std::string(GUARD_SYSTEM_PYTHON) + " " + GUARD_SOURCE_DIR + "/scripts/reference/smolvla_reference.py " +
                             dir + " " + dir + "/inputs.safetensors ";
  ASSERT_EQ(std::system((script + dir + "/fp32.safetensors").c_str()), 0);
  ASSERT_EQ(std::system((script + dir + "/bf16.safetensors --expert-bf16").c_str()), 0);
  const auto fp32 = guard::to_tensors(guard::io::read_safetensors(dir + "/fp32.safetensors"));
  const auto bf16 = guard::to_tensors(guard::io::read_safetensors(dir + "/bf16.safetensors"));
  const auto chunk = q->sample(q->encode(in).cache, noise);
  const double scale = 1.0 + chunk.abs().max().item<double>();
  const double d32 = (chunk - fp32.at("chunk")).abs().max().item<double>();
  const double d16 = (chunk - bf16.at("chunk")).abs().max().item<double>();
  std::printf("max |chunk| %.4f, float32 reference %.3g, bf16-expert reference %.3g (tolerance %.3g)\n", scale - 1, d32, d16,
              kBf16ActionTolerance * scale);
  EXPECT_LT(d32, 2e-4);
  EXPECT_LT(d16, kBf16ActionTolerance * scale);
  // the bf16 expert really is another computation: beyond float32's tolerance
  EXPECT_GT(d16, 2e-4);
}
