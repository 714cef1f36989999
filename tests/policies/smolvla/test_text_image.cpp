// Tests of the tokenizer (hand-built WordLevel and byte-level BPE files with
// hand-derived encodings) and of the image preprocessing (closed forms).
#include <gtest/gtest.h>
#include <torch/torch.h>

#include "guard/policies/smolvla/preprocess.h"
#include "guard/policies/smolvla/tokenizer.h"

using namespace guard::smolvla;

TEST(SmolvlaTokenizer, WordLevelWithWhitespaceSplit) {
  const std::string j = R"({"model":{"type":"WordLevel","vocab":{"[UNK]":0,"[PAD]":1,"pick":2,"up":3,"the":4,"cube":5,".":6,"\n":7},
    "unk_token":"[UNK]"},"pre_tokenizer":{"type":"Whitespace"},
    "added_tokens":[{"id":1,"content":"[PAD]","special":true},{"id":7,"content":"\n","special":true}]})";
  auto t = Tokenizer::from_json(j, "wl.json");
  EXPECT_EQ(t.model_type(), "WordLevel");
  EXPECT_EQ(t.pad_id(), 1);
  EXPECT_EQ(t.encode("pick up the  red cube."), (std::vector<std::int64_t>{2, 3, 4, 0, 5, 6}));
  auto e = t.encode_task("pick up the cube", 6);
  EXPECT_EQ(e.ids, (std::vector<std::int64_t>{2, 3, 4, 5, 7, 1}));
  EXPECT_EQ(e.mask, (std::vector<bool>{true, true, true, true, true, false}));
  EXPECT_EQ(t.encode_task("pick up the cube", 3).ids, (std::vector<std::int64_t>{2, 3, 4}));  // truncated
  EXPECT_EQ(t.id_to_token(5), "cube");
  EXPECT_EQ(t.id_to_token(7), "\n");
  EXPECT_EQ(t.id_to_token(99), "");
}

// The batch tensors of one tokenised instruction: every row equals the ids and the
// mask entry by entry, in the dtypes the prefix expects; a length mismatch is refused.
TEST(SmolvlaTokenizer, LanguageTensorsRepeatTheTextOverTheBatch) {
  TokenizedText text;
  text.ids = {2, 3, 4, 5, 7, 1};
  text.mask = {true, true, true, true, true, false};
  const auto lt = language_tensors(text, 3);
  ASSERT_EQ(lt.tokens.sizes(), (std::vector<std::int64_t>{3, 6}));
  ASSERT_EQ(lt.mask.sizes(), (std::vector<std::int64_t>{3, 6}));
  EXPECT_EQ(lt.tokens.scalar_type(), torch::kLong);
  EXPECT_EQ(lt.mask.scalar_type(), torch::kBool);
  for (std::int64_t b = 0; b < 3; ++b)
    for (std::int64_t i = 0; i < 6; ++i) {
      EXPECT_EQ(lt.tokens[b][i].item<std::int64_t>(), text.ids[static_cast<std::size_t>(i)]);
      EXPECT_EQ(lt.mask[b][i].item<bool>(), text.mask[static_cast<std::size_t>(i)]);
    }
  text.mask.pop_back();
  EXPECT_THROW(language_tensors(text, 2), std::invalid_argument);
}

TEST(SmolvlaTokenizer, ByteLevelBpe) {
  // Byte-level symbols: ' ' -> "Ġ" (U+0120), '\n' -> "Ċ" (U+010A).
  const std::string j = R"({"model":{"type":"BPE","vocab":{"a":0,"b":1,"c":2,"Ġ":3,"Ċ":4,"ab":5,"Ġa":6,"Ġab":7,"abc":8,"1":9,"2":10},
    "merges":["Ġ a","a b","Ġa b",["ab","c"]]},
    "pre_tokenizer":{"type":"Sequence","pretokenizers":[{"type":"Digits","individual_digits":true},{"type":"ByteLevel","add_prefix_space":false}]},
    "added_tokens":[{"id":11,"content":"<|im_end|>","special":true}]})";
  auto t = Tokenizer::from_json(j, "bpe.json");
  EXPECT_EQ(t.model_type(), "BPE");
  EXPECT_EQ(t.pad_id(), 11);
  // "abc ab" -> pieces "abc", " ab"; lowest rank first: [ab]c -> abc (8); [Ġa]b -> Ġab (7).
  EXPECT_EQ(t.encode("abc ab"), (std::vector<std::int64_t>{8, 7}));
  // Digits one by one; "\n" is its own byte symbol; added token verbatim.
  EXPECT_EQ(t.encode("12\n"), (std::vector<std::int64_t>{9, 10, 4}));
  EXPECT_EQ(t.encode("ab<|im_end|>c"), (std::vector<std::int64_t>{5, 11, 2}));
  // Two spaces before a word: the first stays alone, the second prefixes the word.
  EXPECT_EQ(t.encode("a  a"), (std::vector<std::int64_t>{0, 3, 6}));
  auto e = t.encode_task("ab", 4);
  EXPECT_EQ(e.ids, (std::vector<std::int64_t>{5, 4, 11, 11}));
  EXPECT_EQ(e.mask, (std::vector<bool>{true, true, false, false}));
  EXPECT_THROW(t.encode("x"), std::runtime_error);  // no id, no unk
}

TEST(SmolvlaTokenizer, BadFilesNameTheField) {
  try {
    Tokenizer::from_json(R"({"model":{"type":"Unigram","vocab":{}}})", "t.json");
    FAIL();
  } catch (const std::runtime_error& e) {
    EXPECT_NE(std::string(e.what()).find("t.json: model.type = 'Unigram'"), std::string::npos);
  }
  EXPECT_THROW(Tokenizer::from_json(R"({"model":{"type":"BPE","vocab":{"a":0}}})", "t.json"), std::runtime_error);
  EXPECT_THROW(Tokenizer::from_file("/nonexistent/tokenizer.json"), std::runtime_error);
}

TEST(SmolvlaPreprocess, ResizeWithLeftTopPadding) {
  // A constant 0.25 image of 2:1 aspect (h = 4, w = 8) into 8 x 8: no resize, 4 rows of top padding.
  auto img = torch::full({1, 3, 4, 8}, 0.25);
  auto out = preprocess_images(img, 8);
  ASSERT_EQ(out.sizes(), (std::vector<std::int64_t>{1, 3, 8, 8}));
  EXPECT_TRUE(torch::allclose(out.narrow(2, 0, 4), torch::full({1, 3, 4, 8}, -1.0)));
  EXPECT_TRUE(torch::allclose(out.narrow(2, 4, 4), torch::full({1, 3, 4, 8}, -0.5)));
  // 16 x 8 (tall) into 8 x 8: resized to 8 x 4, 4 columns of left padding; bilinear keeps constants.
  auto tall = torch::full({1, 3, 16, 8}, 1.0);
  auto o2 = preprocess_images(tall, 8);
  EXPECT_TRUE(torch::allclose(o2.narrow(3, 0, 4), torch::full({1, 3, 8, 4}, -1.0)));
  EXPECT_TRUE(torch::allclose(o2.narrow(3, 4, 4), torch::full({1, 3, 8, 4}, 1.0)));
  // A horizontal ramp halves exactly: align_corners=false averages pixel pairs.
  auto ramp = torch::arange(8, torch::kFloat).div(8.0).view({1, 1, 1, 8}).expand({1, 3, 8, 8}).contiguous();
  auto o3 = preprocess_images(ramp, 4);
  for (int j = 0; j < 4; ++j) EXPECT_NEAR(o3[0][0][0][j].item<double>(), ((2 * j + 0.5) / 8.0) * 2 - 1, 1e-6);
  // uint8 frames.
  auto frames = torch::full({1, 8, 8, 3}, 255, torch::kUInt8);
  EXPECT_TRUE(torch::allclose(preprocess_frames_u8(frames, 8), torch::ones({1, 3, 8, 8})));
  EXPECT_THROW(preprocess_images(torch::zeros({1, 4, 8, 8}), 8), std::invalid_argument);
}
