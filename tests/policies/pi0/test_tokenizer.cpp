// Pi0's sentencepiece tokenizer on a tiny model the test trains with the
// library's trainer (the real PaliGemma model cannot be downloaded here):
// [<bos>] + pieces + "\n", right padding with a false mask, truncation, and a
// folder that ships the model finds it. The binary links libtorch: that it runs
// at all shows the shim keeps sentencepiece's protobuf away from libtorch's.
#include <gtest/gtest.h>

#include <filesystem>
#include <fstream>
#include <map>

#include "guard/policies/pi0/checkpoint.h"
#include "guard/policies/pi0/tokenizer.h"
#include "policies/pi0/fixtures.h"

using namespace guard::pi0;

namespace {

// Trains a tiny unigram model on the tabletop instructions; "\n" is a user-defined piece (as in PaliGemma's).
std::string train_tiny_model(const std::string& dir) {
  const std::string corpus = dir + "/corpus.txt";
  std::ofstream f(corpus);
  for (int rep = 0; rep < 20; ++rep)
    f << "pick up the red cube and put it in the bowl\nopen the drawer\nclose the drawer\npress the button\n"
         "stack the green cube on the blue cube\npush the cube to the target\nput the cube in the basket\n";
  f.close();
  const std::string prefix = dir + "/spm";
  const std::map<std::string, std::string> args{
      {"input", corpus}, {"model_prefix", prefix}, {"vocab_size", "30"}, {"hard_vocab_limit", "false"}, {"model_type", "unigram"},
      {"pad_id", "0"}, {"unk_id", "1"}, {"bos_id", "2"}, {"eos_id", "3"}, {"user_defined_symbols", "\n"},
      {"normalization_rule_name", "identity"}, {"add_dummy_prefix", "false"}, {"remove_extra_whitespaces", "false"},
      {"minloglevel", "2"}};
  train_sentencepiece(args);
  return prefix + ".model";
}

}  // namespace

TEST(Pi0Tokenizer, BosPiecesNewlineAndPadding) {
  const auto dir = pi0_test::tmp_dir("tok");
  Pi0Tokenizer tok(train_tiny_model(dir));
  EXPECT_EQ(tok.bos_id(), 2);
  EXPECT_EQ(tok.pad_id(), 0);
  const auto pieces = tok.encode_plain("open the drawer");
  const auto nl = tok.encode_plain("\n");
  ASSERT_FALSE(pieces.empty());
  ASSERT_EQ(nl.size(), 1u);  // "\n" is one piece (id 4, the user-defined symbol after pad/unk/bos/eos)
  EXPECT_EQ(nl[0], 4);
  const auto t = tok.encode("open the drawer", 24);
  ASSERT_EQ(t.ids.size(), 24u);
  ASSERT_EQ(t.mask.size(), 24u);
  const std::size_t n = 1 + pieces.size() + nl.size();
  ASSERT_LT(n, 24u);
  EXPECT_EQ(t.ids[0], 2);
  for (std::size_t i = 0; i < pieces.size(); ++i) EXPECT_EQ(t.ids[1 + i], pieces[i]);
  EXPECT_EQ(t.ids[n - 1], nl[0]);
  for (std::size_t i = 0; i < n; ++i) EXPECT_TRUE(t.mask[i]) << i;
  for (std::size_t i = n; i < 24; ++i) {
    EXPECT_FALSE(t.mask[i]) << i;
    EXPECT_EQ(t.ids[i], 0) << i;
  }
  // different instructions, different tokens; truncation keeps the first max_length
  EXPECT_NE(tok.encode("close the drawer", 24).ids, t.ids);
  const auto cut = tok.encode("open the drawer", 2);
  EXPECT_EQ(cut.ids, (std::vector<std::int64_t>{2, pieces[0]}));
  EXPECT_EQ(cut.mask, (std::vector<bool>{true, true}));
}

TEST(Pi0Tokenizer, FolderShipsItsModelAndBadFilesAreNamed) {
  const auto dir = pi0_test::tmp_dir("tok_folder");
  const auto model = train_tiny_model(dir);
  const auto ckpt = dir + "/ckpt";
  Pi0SaveOptions o;
  o.tokenizer_model = model;
  write_random_pi0(ckpt, Pi0Config::tiny(), 51, o);
  const auto found = find_pi0_tokenizer(ckpt);
  EXPECT_EQ(found, ckpt + "/tokenizer.model");
  EXPECT_EQ(Pi0Tokenizer(found).encode("press the button", 10).ids, Pi0Tokenizer(model).encode("press the button", 10).ids);
  std::ofstream(dir + "/bad.model") << "not a model";
  try {
    Pi0Tokenizer bad(dir + "/bad.model");
    FAIL();
  } catch (const std::runtime_error& e) {
    EXPECT_NE(std::string(e.what()).find("bad.model"), std::string::npos) << e.what();
  }
}
