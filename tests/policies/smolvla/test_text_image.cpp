// Tests of the tokenizer (hand-built WordLevel and byte-level BPE files with
// hand-derived encodings) and of the image preprocessing (closed forms).
#include <gtest/gtest.h>
#include <sys/stat.h>
#include <torch/torch.h>

#include <filesystem>
#include <fstream>

#include "guard/policies/smolvla/preprocess.h"
#include "guard/policies/smolvla/tokenizer.h"
#include "guard_test_config.h"
#include "io/nonregular_files.h"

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

namespace {

std::string tokenizer_error(const std::string& text) {
  try {
    Tokenizer::from_json(text, "t.json");
  } catch (const std::exception& e) {
    return e.what();
  }
  return "";
}

// A BPE tokenizer.json with the given pre_tokenizer and decoder members ("" leaves the key out).
std::string bpe_json(const std::string& pre, const std::string& decoder) {
  std::string j = R"({"model":{"type":"BPE","vocab":{"a":0,"b":1,"c":2,"ab":3,"abc":4,"Ġ":5,"Ġa":6,"[UNK]":7},
    "merges":["a b","ab c","Ġ a"],"unk_token":"[UNK]"})";
  if (!pre.empty()) j += R"(,"pre_tokenizer":)" + pre;
  if (!decoder.empty()) j += R"(,"decoder":)" + decoder;
  return j + "}";
}

}  // namespace

// The decoder plays no part in encoding: a valid BPE file with "decoder": null or
// no decoder key loads and encodes exactly as with one (both used to be refused
// with nlohmann's "type_error.306" when the pre-tokenizer is not ByteLevel).
TEST(SmolvlaTokenizer, BpeWithoutDecoderLoadsAndEncodesTheSame) {
  const std::string text = "abc ab cab x";
  // Not byte-level (Whitespace split): "abc" -> 4, "ab" -> 3, "cab" -> c ab -> 2 3, "x" -> unk 7.
  const auto with = Tokenizer::from_json(bpe_json(R"({"type":"Whitespace"})", R"({"type":"BPEDecoder"})"), "t.json");
  ASSERT_EQ(with.encode(text), (std::vector<std::int64_t>{4, 3, 2, 3, 7}));
  for (const std::string decoder : {"null", ""}) {
    const auto t = Tokenizer::from_json(bpe_json(R"({"type":"Whitespace"})", decoder), "t.json");
    EXPECT_EQ(t.encode(text), with.encode(text)) << "decoder: " << (decoder.empty() ? "(absent)" : decoder);
    const auto no_pre = Tokenizer::from_json(bpe_json("null", decoder), "t.json");
    EXPECT_EQ(no_pre.encode(text), with.encode(text)) << "decoder: " << decoder;
  }
  // Byte-level: the same with a ByteLevel decoder, a null one or none (" a" -> "Ġa" = 6).
  const std::string byte_level = R"({"type":"ByteLevel","add_prefix_space":false})";
  const auto bl = Tokenizer::from_json(bpe_json(byte_level, R"({"type":"ByteLevel"})"), "t.json");
  ASSERT_EQ(bl.encode("abc a"), (std::vector<std::int64_t>{4, 6}));
  for (const std::string decoder : {"null", ""})
    EXPECT_EQ(Tokenizer::from_json(bpe_json(byte_level, decoder), "t.json").encode("abc a"), bl.encode("abc a"));
}

// Wrong JSON types anywhere in tokenizer.json are one line naming the file, the
// JSON path and what was expected (they surfaced as "[json.exception.type_error.302]").
TEST(SmolvlaTokenizer, TypeErrorsNameTheFileAndField) {
  const std::string ok_model = R"("model":{"type":"BPE","vocab":{"a":0,"b":1,"ab":2},"merges":["a b"]})";
  ASSERT_EQ(tokenizer_error("{" + ok_model + "}"), "");
  const std::vector<std::pair<std::string, std::string>> cases = {
      {R"([1, 2])", "t.json: expected an object, found array [1,2]"},
      {R"({"model":"BPE"})", "t.json: model: expected an object, found string \"BPE\""},
      {R"({"model":{"type":7,"vocab":{}}})", "t.json: model.type: expected a string, found integer 7"},
      {R"({"model":{"type":"BPE","vocab":[1]}})", "t.json: model.vocab: expected an object, found array [1]"},
      {R"({"model":{"type":"BPE","vocab":{"a":0},"merges":"a b"}})", "t.json: model.merges: expected an array, found string \"a b\""},
      {R"({"model":{"type":"BPE","vocab":{"a":0},"merges":[[1,2]]}})", "t.json: model.merges[0][0]: expected a string, found integer 1"},
      {R"({"model":{"type":"BPE","vocab":{"a":0},"merges":[{"a":"b"}]}})", "t.json: model.merges[0]: expected \"a b\" or [a, b], found object {\"a\":\"b\"}"},
      {R"({"model":{"type":"WordLevel","vocab":{"a":0},"unk_token":5}})", "t.json: model.unk_token: expected a string, found integer 5"},
      {"{" + ok_model + R"(,"pre_tokenizer":"ByteLevel"})", "t.json: pre_tokenizer: expected an object, found string \"ByteLevel\""},
      {"{" + ok_model + R"(,"pre_tokenizer":{"type":"Sequence","pretokenizers":[{"type":"Digits","individual_digits":"yes"}]}})",
       "t.json: pre_tokenizer.pretokenizers[0].individual_digits: expected true or false, found string \"yes\""},
      {"{" + ok_model + R"(,"pre_tokenizer":{"type":"Sequence","pretokenizers":[3]}})", "t.json: pre_tokenizer.pretokenizers[0]: expected an object, found integer 3"},
      {"{" + ok_model + R"(,"decoder":"ByteLevel"})", "t.json: decoder: expected an object, found string \"ByteLevel\""},
      {"{" + ok_model + R"(,"added_tokens":{"id":3}})", "t.json: added_tokens: expected an array, found object {\"id\":3}"},
      {"{" + ok_model + R"(,"added_tokens":[{"id":"3","content":"<x>"}]})", "t.json: added_tokens[0].id: expected an integer in [0, 2147483647], found string \"3\""},
      {"{" + ok_model + R"(,"added_tokens":[{"id":3,"content":["x"]}]})", "t.json: added_tokens[0].content: expected a string, found array [\"x\"]"},
      {"{" + ok_model + R"(,"padding":{"pad_id":"0"}})", "t.json: padding.pad_id: expected an integer in [0, 2147483647], found string \"0\""},
      {"{" + ok_model + R"(,"padding":[0]})", "t.json: padding: expected an object, found array [0]"},
      // found by fuzz_tokenizer: a pad id past the vocabulary would index past the embedding table
      {"{" + ok_model + R"(,"padding":{"pad_id":3}})", "t.json: padding.pad_id: expected an id of the vocabulary (0..2), found 3"},
      // found by fuzz_tokenizer: an empty vocabulary loaded, and its to_json() (pad id 0) did not load back
      {R"({"model": {"type": "WordLevel", "vocab": {}}})", "t.json: model.vocab: expected at least one token (or added_tokens), found none"},
      // found by fuzz_tokenizer: one content added with two ids encoded as one and wrote back as the other
      {"{" + ok_model + R"(,"added_tokens":[{"id":1,"content":"<x>"},{"id":2,"content":"<x>"}]})",
       "t.json: added_tokens[1]: content \"<x>\" is already an added token with id 1, found id 2"},
  };
  for (const auto& c : cases) {
    const auto e = tokenizer_error(c.first);
    EXPECT_EQ(e, c.second) << c.first;
    EXPECT_EQ(e.find("json.exception"), std::string::npos) << e;
  }
}

// The same added token listed twice with one id is harmless and still loads; its
// to_json() loads back and encodes the same (the refusal above is for two ids only).
TEST(SmolvlaTokenizer, RepeatedAddedTokenWithOneIdRoundTrips) {
  const auto t = Tokenizer::from_json(R"({"model":{"type":"WordLevel","vocab":{"[PAD]":0,"red":1,"cube":2},"unk_token":"[PAD]"},
    "added_tokens":[{"id":3,"content":"<x>"},{"id":3,"content":"<x>"}]})", "t.json");
  const std::vector<std::int64_t> want = {1, 3, 2};
  EXPECT_EQ(t.encode("red <x> cube"), want);
  const auto back = Tokenizer::from_json(t.to_json(), "back.json");
  EXPECT_EQ(back.encode("red <x> cube"), want);
  EXPECT_EQ(back.to_json(), t.to_json());
}

// Token ids beyond 2^31 - 1 (or negative) are refused: vocab_size() = max id + 1
// overflowed int64 for an id of 2^63 - 1.
TEST(SmolvlaTokenizer, ExtremeIdsAreRefused) {
  for (const std::string id : {"9223372036854775807", "18446744073709551615", "2147483648", "-1"}) {
    const auto e = tokenizer_error(R"({"model":{"type":"WordLevel","vocab":{"a":0,"b":)" + id + "}}}");
    EXPECT_EQ(e.rfind("t.json: model.vocab.b: expected an integer in [0, 2147483647], found integer " + id, 0), 0u) << e;
    const auto e2 = tokenizer_error(R"({"model":{"type":"WordLevel","vocab":{"a":0}},"added_tokens":[{"id":)" + id +
                                    R"(,"content":"<x>"}]})");
    EXPECT_EQ(e2.rfind("t.json: added_tokens[0].id: expected an integer in [0, 2147483647]", 0), 0u) << e2;
  }
  const auto t = Tokenizer::from_json(R"({"model":{"type":"WordLevel","vocab":{"a":0,"b":2147483647}}})", "t.json");
  EXPECT_EQ(t.vocab_size(), std::int64_t{2147483648});
}

// A FIFO or a directory given as tokenizer.json is refused before open() (a FIFO
// used to block the load forever).
TEST(SmolvlaTokenizer, NonRegularFilesAreRefused) {
  namespace fs = std::filesystem;
  const fs::path dir = fs::path(GUARD_BINARY_DIR) / "test_tmp" / "tokenizer_nonregular";
  fs::remove_all(dir);
  fs::create_directories(dir / "tokenizer.json");
  const std::string fifo = (dir / "fifo.json").string();
  ASSERT_EQ(::mkfifo(fifo.c_str(), 0600), 0) << fifo;
  EXPECT_EQ(guard_test::error_without_hanging(fifo, [&] { Tokenizer::from_file(fifo); }),
            fifo + ": expected a regular file, found a FIFO");
  const std::string d = (dir / "tokenizer.json").string();
  EXPECT_EQ(guard_test::error_without_hanging(fifo, [&] { Tokenizer::from_file(d); }),
            d + ": expected a regular file, found a directory");
  fs::remove_all(dir);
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
