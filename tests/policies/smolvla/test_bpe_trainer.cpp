// Tests of the in-project byte-level BPE trainer (Tokenizer::train_byte_level_bpe)
// and of decode / to_json: merges derived by hand, decode(encode(t)) == t on seen
// and unseen text (digits, punctuation, UTF-8, invalid bytes), to_json/from_json
// identity and run-to-run determinism, shared pieces on an instruction corpus,
// argument errors, and an independent encoder (Debian's python3, written from
// the BPE definition, not from the C++) giving the same ids on 50 strings.
#include <gtest/gtest.h>
#include <nlohmann/json.hpp>

#include <algorithm>
#include <chrono>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <iostream>
#include <sstream>
#include <stdexcept>
#include <string>
#include <vector>

#include "guard/policies/smolvla/tokenizer.h"
#include "guard_test_config.h"
#include "scratch_dir.h"

using namespace guard::smolvla;
namespace fs = std::filesystem;
using Ids = std::vector<std::int64_t>;

namespace {

std::vector<std::string> repeat(const std::vector<std::pair<std::string, int>>& words) {
  std::vector<std::string> out;
  for (const auto& w : words)
    for (int i = 0; i < w.second; ++i) out.push_back(w.first);
  return out;
}

// 500 templated instructions of the simulated benchmark, in a fixed order.
std::vector<std::string> instruction_corpus() {
  const std::vector<std::string> colors = {"red", "blue", "green", "yellow", "purple", "orange"};
  const std::vector<std::string> objects = {"cube", "block", "ball", "cylinder"};
  const std::vector<std::string> places = {"bowl", "left plate", "right plate", "box"};
  std::vector<std::string> out;
  for (const auto& c : colors)
    for (const auto& o : objects)
      for (const auto& p : places) {
        out.push_back("put the " + c + " " + o + " in the " + p);
        out.push_back("place the " + c + " " + o + " on the " + p);
        out.push_back("pick up the " + c + " " + o + " and place it on the " + p);
        out.push_back("move the " + c + " " + o + " to the " + p);
        out.push_back("push the " + c + " " + o + " toward the " + p);
      }
  for (int i = 0; i < 10; ++i) out.push_back("press the button");
  for (int i = 0; i < 5; ++i) out.push_back("open the drawer");
  for (int i = 0; i < 5; ++i) out.push_back("close the drawer");
  return out;  // 6 * 4 * 4 * 5 + 20 = 500
}

// Strings never seen in training: new words, capitals, digits, punctuation,
// whitespace runs, contractions, multi-byte UTF-8 and bytes that are not UTF-8.
std::vector<std::string> unseen_strings() {
  return {"reddish",
          " reddish",
          "put the reddish sphere in the bowl",
          "Put The PURPLE Cube 42 in bowl #7!",
          "stack 3 cubes, then 12 more...",
          "don't drop it; it's fragile (they'll see)",
          "tabs\tand\nnewlines  and   spaces ",
          "   leading and trailing   ",
          "caf\xc3\xa9 na\xc3\xafve \xe6\x97\xa5\xe6\x9c\xac\xe8\xaa\x9e \xf0\x9f\xa4\x96 \xe2\x86\x92 \xc3\x9f",
          "\x01\x02\x7f \xff\xfe\x80 \xc3",
          std::string("nul\0byte", 8),
          "",
          " ",
          "\n",
          "a",
          "zzzzzzzz",
          "x_y-z+w=0",
          "PICK UP THE RED CUBE",
          "place it on the plate\n\n",
          "press the button twice, then press it again"};
}

// The model.merges of a tokenizer's JSON, as "a b" strings.
std::vector<std::string> merges_of(const Tokenizer& t) {
  const auto j = nlohmann::json::parse(t.to_json());
  std::vector<std::string> out;
  for (const auto& m : j["model"]["merges"]) out.push_back(m.get<std::string>());
  return out;
}

std::vector<std::string> tokens_of(const Tokenizer& t, const Ids& ids) {
  std::vector<std::string> out;
  for (auto id : ids) out.push_back(t.id_to_token(id));
  return out;
}

std::string invalid_argument_of(const std::vector<std::string>& texts, std::int64_t vocab_size,
                                const std::vector<std::string>& specials) {
  try {
    Tokenizer::train_byte_level_bpe(texts, vocab_size, specials);
  } catch (const std::invalid_argument& e) {
    return e.what();
  }
  return "(no std::invalid_argument)";
}

std::string tmp_dir(const std::string& name) {
  const auto d = guard::testing::scratch_dir("guard_test_bpe_trainer_") / name;
  fs::remove_all(d);
  fs::create_directories(d);
  return d.string();
}

}  // namespace

// The classic corpus low x5, lower x2, newest x6, widest x3 (one word per text, so
// no "Ġ" prefix). Pair counts over all positions, times the word counts:
//   l o 7, o w 7, w e 8, e r 2, n e 6, e w 6, e s 9, s t 9, w i 3, i d 3, d e 3.
//  1. "e s" (9; ties with "s t" 9, "e" < "s")  -> newest = n e w es t, widest = w i d es t
//  2. "es t" (9)                                -> n e w est, w i d est
//  3. "l o" (7; ties with "o w" 7, "l" < "o")   -> lo w, lo w e r
//  4. "lo w" (7)                                -> low, low e r  (w e is now 2: lower only)
//  5. "e w" (6; ties "n e" 6 and "w est" 6)     -> n ew est
//  6. "ew est" (6; ties "n ew" 6, "ew" < "n")    -> n ewest
//  7. "n ewest" (6)                             -> newest
//  8. "d est" (3; ties "i d", "w i")            -> w i dest
//  9. "i dest" (3; ties "w i")                  -> w idest
// 10. "w idest" (3)                             -> widest
// 11. "e r" (2; ties "low e", "e" < "low")      -> low er
// 12. "low er" (2)                              -> lower
// Then every word is one symbol: no pair is left, training stops at 258 + 12 ids.
TEST(BpeTrainer, HandComputedMergesInOrder) {
  const auto texts = repeat({{"low", 5}, {"lower", 2}, {"newest", 6}, {"widest", 3}});
  const auto t = Tokenizer::train_byte_level_bpe(texts, 1000);
  const std::vector<std::string> expected = {"e s",     "es t",  "l o",    "lo w",    "e w",  "ew est",
                                             "n ewest", "d est", "i dest", "w idest", "e r",  "low er"};
  EXPECT_EQ(merges_of(t), expected);
  EXPECT_EQ(t.vocab_size(), 2 + 256 + 12);
  EXPECT_EQ(t.model_type(), "BPE");
  // Layout: <pad> 0 (the pad id), "\n" 1, byte b at 2 + b, merges from 258 in order.
  EXPECT_EQ(t.token_to_id("<pad>"), 0);
  EXPECT_EQ(t.pad_id(), 0);
  EXPECT_EQ(t.token_to_id("\n"), 1);
  EXPECT_EQ(t.token_to_id("a"), 2 + 'a');
  EXPECT_EQ(t.token_to_id("\xc4\xa0"), 2 + ' ');   // "Ġ" spells the space byte
  EXPECT_EQ(t.token_to_id("\xc4\x80"), 2 + 0);     // "Ā" spells byte 0
  EXPECT_EQ(t.token_to_id("\xc3\xbf"), 2 + 255);   // "ÿ" spells byte 255
  EXPECT_EQ(t.token_to_id("es"), 258);
  EXPECT_EQ(t.token_to_id("lower"), 269);
  EXPECT_EQ(t.token_to_id("<unk>"), -1);  // no unk token: every byte has an id
  // Encoding applies the merges by rank: "lowest" -> l o w es t -> l o w est -> lo w est -> low est.
  EXPECT_EQ(tokens_of(t, t.encode("lowest")), (std::vector<std::string>{"low", "est"}));
  EXPECT_EQ(t.encode("newest"), (Ids{264}));
  EXPECT_EQ(t.encode("widest lower"), (Ids{267, 2 + ' ', 269}));  // " lower" was never seen: Ġ stays apart
  // The vocabulary limit stops after the first five merges.
  const auto t5 = Tokenizer::train_byte_level_bpe(texts, 263);
  EXPECT_EQ(merges_of(t5), (std::vector<std::string>{"e s", "es t", "l o", "lo w", "e w"}));
  EXPECT_EQ(t5.vocab_size(), 263);
  // No merges at all at the smallest size.
  const auto t0 = Tokenizer::train_byte_level_bpe(texts, 258);
  EXPECT_TRUE(merges_of(t0).empty());
  EXPECT_EQ(t0.encode("low"), (Ids{2 + 'l', 2 + 'o', 2 + 'w'}));
  // A pair seen once is not merged: one "ab" gives nothing, two give "a b".
  EXPECT_TRUE(merges_of(Tokenizer::train_byte_level_bpe({"ab"}, 1000)).empty());
  EXPECT_EQ(merges_of(Tokenizer::train_byte_level_bpe({"ab", "ab"}, 1000)), (std::vector<std::string>{"a b"}));
  // Words keep their leading space ("Ġ" = C4 A0), and pairs are counted per position:
  // " aa aa" -> words "Ġaa" twice: "Ġ a" 2, "a a" 2; "a a" < "Ġ a" (0x61 < 0xC4) goes first.
  EXPECT_EQ(merges_of(Tokenizer::train_byte_level_bpe({" aa aa"}, 1000)),
            (std::vector<std::string>{"a a", "\xc4\xa0 aa"}));
}

TEST(BpeTrainer, DecodeInvertsEncodeOnSeenAndUnseenText) {
  const auto corpus = instruction_corpus();
  const auto t = Tokenizer::train_byte_level_bpe(corpus, 512);
  const std::int64_t newline = t.token_to_id("\n");
  ASSERT_EQ(newline, 1);
  auto check = [&](const std::string& s) {
    const auto ids = t.encode(s);
    for (auto id : ids) {
      EXPECT_GE(id, 1) << "'" << s << "' gave the pad id";  // never <pad>, and there is no unk
      EXPECT_LT(id, t.vocab_size());
      if (id == newline) EXPECT_NE(s.find('\n'), std::string::npos);
    }
    EXPECT_EQ(t.decode(ids), s);
    EXPECT_EQ(t.decode(ids, false), s);  // no special token in it
  };
  for (const auto& s : corpus) check(s);
  for (const auto& s : unseen_strings()) check(s);
  // Every single byte, and all bytes in one string.
  std::string all;
  for (int b = 0; b < 256; ++b) {
    check(std::string(1, static_cast<char>(b)));
    all.push_back(static_cast<char>(b));
  }
  check(all);
  // SmolVLA's language input: task + "\n", right-padded with <pad>; decode skips the
  // special <pad> and keeps the "\n" (a non-special added token).
  const auto task = t.encode_task("press the button", 12);
  ASSERT_EQ(task.ids.size(), 12u);
  const auto n_real = std::count(task.mask.begin(), task.mask.end(), true);
  EXPECT_EQ(task.ids[static_cast<std::size_t>(n_real - 1)], newline);
  EXPECT_EQ(task.ids.back(), t.pad_id());
  EXPECT_EQ(t.decode(task.ids), "press the button\n");
  std::string padded = "press the button\n";
  for (auto i = n_real; i < 12; ++i) padded += "<pad>";
  EXPECT_EQ(t.decode(task.ids, false), padded);
  // The added token is matched verbatim in text, as encode does everywhere.
  EXPECT_EQ(t.encode("<pad>"), (Ids{0}));
  EXPECT_EQ(t.decode(t.encode("<pad>put<pad>")), "put");
  // An id with no token is refused.
  EXPECT_THROW(t.decode({t.vocab_size()}), std::invalid_argument);
  EXPECT_THROW(t.decode({-1}), std::invalid_argument);
}

TEST(BpeTrainer, JsonRoundTripAndDeterminism) {
  const auto corpus = instruction_corpus();
  const auto t = Tokenizer::train_byte_level_bpe(corpus, 512);
  const std::string text = t.to_json();
  const auto back = Tokenizer::from_json(text, "trained.json");
  EXPECT_EQ(back.vocab_size(), t.vocab_size());
  EXPECT_EQ(back.pad_id(), t.pad_id());
  EXPECT_EQ(back.model_type(), "BPE");
  EXPECT_EQ(back.to_json(), text);
  std::vector<std::string> probes = corpus;
  for (const auto& s : unseen_strings()) probes.push_back(s);
  for (const auto& s : probes) {
    EXPECT_EQ(back.encode(s), t.encode(s)) << s;
    EXPECT_EQ(back.decode(back.encode(s)), s);
  }
  for (std::int64_t id = 0; id < t.vocab_size(); ++id) EXPECT_EQ(back.id_to_token(id), t.id_to_token(id)) << id;
  // Same texts: the same JSON byte for byte; the order of the texts plays no part.
  EXPECT_EQ(Tokenizer::train_byte_level_bpe(corpus, 512).to_json(), text);
  auto reversed = corpus;
  std::reverse(reversed.begin(), reversed.end());
  EXPECT_EQ(Tokenizer::train_byte_level_bpe(reversed, 512).to_json(), text);
  // Hugging Face's layout.
  const auto j = nlohmann::json::parse(text);
  EXPECT_EQ(j["model"]["type"], "BPE");
  EXPECT_EQ(j["model"]["vocab"].size(), static_cast<std::size_t>(t.vocab_size()));
  EXPECT_EQ(j["model"]["merges"].size(), static_cast<std::size_t>(t.vocab_size() - 258));
  EXPECT_TRUE(j["model"]["unk_token"].is_null());
  EXPECT_EQ(j["pre_tokenizer"]["type"], "ByteLevel");
  EXPECT_EQ(j["pre_tokenizer"]["add_prefix_space"], false);
  EXPECT_EQ(j["decoder"]["type"], "ByteLevel");
  EXPECT_EQ(j["padding"]["pad_id"], 0);
  EXPECT_EQ(j["padding"]["pad_token"], "<pad>");
  ASSERT_EQ(j["added_tokens"].size(), 2u);
  EXPECT_EQ(j["added_tokens"][0]["content"], "<pad>");
  EXPECT_EQ(j["added_tokens"][0]["special"], true);
  EXPECT_EQ(j["added_tokens"][1]["content"], "\n");
  EXPECT_EQ(j["added_tokens"][1]["id"], 1);
  EXPECT_EQ(j["added_tokens"][1]["special"], false);
  // More special tokens shift the layout; they are skipped by decode.
  const auto t3 = Tokenizer::train_byte_level_bpe(corpus, 300, {"<pad>", "<unk>", "<|im_end|>"});
  EXPECT_EQ(t3.vocab_size(), 300);
  EXPECT_EQ(t3.token_to_id("<|im_end|>"), 2);
  EXPECT_EQ(t3.token_to_id("\n"), 3);
  EXPECT_EQ(t3.token_to_id("a"), 4 + 'a');
  EXPECT_EQ(t3.decode(t3.encode("put<|im_end|> it<unk>\n")), "put it\n");
  EXPECT_EQ(Tokenizer::from_json(t3.to_json(), "t3.json").to_json(), t3.to_json());
}

// A hand-written byte-level file (single digits, an added token) and a WordLevel
// tokenizer survive to_json/from_json; WordLevel decodes by joining with spaces.
TEST(BpeTrainer, LoadedTokenizersWriteBackAndDecode) {
  const std::string bpe = R"({"model":{"type":"BPE","vocab":{"a":0,"b":1,"c":2,"Ġ":3,"Ċ":4,"ab":5,"Ġa":6,"Ġab":7,"abc":8,"1":9,"2":10},
    "merges":["Ġ a","a b","Ġa b",["ab","c"]]},
    "pre_tokenizer":{"type":"Sequence","pretokenizers":[{"type":"Digits","individual_digits":true},{"type":"ByteLevel","add_prefix_space":false}]},
    "added_tokens":[{"id":11,"content":"<|im_end|>","special":true}]})";
  const auto t = Tokenizer::from_json(bpe, "bpe.json");
  const auto back = Tokenizer::from_json(t.to_json(), "again.json");
  for (const std::string s : {"abc ab", "12\n", "ab<|im_end|>c", "a  a", "21 cab"}) {
    EXPECT_EQ(back.encode(s), t.encode(s)) << s;
    EXPECT_EQ(t.decode(t.encode(s)), [&] {
      std::string r = s;
      const auto at = r.find("<|im_end|>");
      if (at != std::string::npos) r.erase(at, 10);
      return r;
    }()) << s;
  }
  EXPECT_EQ(back.encode("12"), (Ids{9, 10}));  // single digits survived
  EXPECT_EQ(back.pad_id(), 11);
  EXPECT_EQ(back.to_json(), t.to_json());
  EXPECT_EQ(t.decode({7, 11, 2}, false), " ab<|im_end|>c");

  const auto wl = Tokenizer::build_word_level({"pick up the cube", "open the drawer"});
  const auto wl_back = Tokenizer::from_json(wl.to_json(), "wl.json");
  EXPECT_EQ(wl_back.model_type(), "WordLevel");
  EXPECT_EQ(wl_back.to_json(), wl.to_json());
  for (const std::string s : {"pick up the cube", "open the  drawer.", "lift the box\n"})
    EXPECT_EQ(wl_back.encode(s), wl.encode(s)) << s;
  EXPECT_EQ(wl.decode(wl.encode("pick up  the cube")), "pick up the cube");
  const auto task = wl.encode_task("open the drawer", 6);
  EXPECT_EQ(wl.decode(task.ids), "open the drawer");  // [PAD] and "\n" are special there
  EXPECT_EQ(wl.decode(task.ids, false), "open the drawer \n [PAD] [PAD]");
  EXPECT_EQ(wl.decode(wl.encode("lift the box")), "[UNK] the [UNK]");
}

// After training on the instruction corpus, frequent words are single tokens,
// paraphrases share their pieces and an unseen word is built of learned pieces.
TEST(BpeTrainer, ParaphrasesSharePieces) {
  const auto corpus = instruction_corpus();
  ASSERT_EQ(corpus.size(), 500u);
  const auto t0 = std::chrono::steady_clock::now();
  const auto t = Tokenizer::train_byte_level_bpe(corpus, 512);
  const double seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  std::cout << "train_byte_level_bpe: 500 instructions, vocab 512 -> " << t.vocab_size() << " ids in " << seconds * 1e3
            << " ms\n";
  EXPECT_LT(seconds, 10.0);  // milliseconds in practice; this only catches a blow-up
  EXPECT_LE(t.vocab_size(), 512);
  // The corpus has fewer distinct pairs than 512 - 258 merges: training ran until no pair was left twice.
  EXPECT_LT(t.vocab_size(), 512);
  for (const std::string w : {"put", "place", " place", " the", " red", " cube", " bowl", " plate", " button", " it"})
    EXPECT_EQ(t.encode(w).size(), 1u) << "'" << w << "' -> " << ::testing::PrintToString(tokens_of(t, t.encode(w)));
  // Two paraphrases differ in their first token only.
  const auto a = t.encode("put the red cube in the bowl");
  const auto b = t.encode("place the red cube in the bowl");
  ASSERT_EQ(a.size(), b.size());
  EXPECT_NE(a[0], b[0]);
  EXPECT_TRUE(std::equal(a.begin() + 1, a.end(), b.begin() + 1));
  EXPECT_EQ(tokens_of(t, a), (std::vector<std::string>{"put", "Ġthe", "Ġred", "Ġcube", "Ġin", "Ġthe", "Ġbowl"}));
  // " reddish" was never seen: it starts with the learned piece "Ġred" and ends in bytes or short pieces.
  const auto r = tokens_of(t, t.encode(" reddish"));
  ASSERT_GE(r.size(), 2u);
  EXPECT_EQ(r[0], "Ġred") << ::testing::PrintToString(r);
  EXPECT_EQ(t.decode(t.encode(" reddish")), " reddish");
  // The same word in a new sentence shares the pieces of the known words around it.
  const auto s = tokens_of(t, t.encode("put the reddish cube in the bowl"));
  EXPECT_EQ(s.front(), "put");
  EXPECT_EQ(std::vector<std::string>(s.end() - 4, s.end()),
            (std::vector<std::string>{"Ġcube", "Ġin", "Ġthe", "Ġbowl"}));
}

TEST(BpeTrainer, BadArgumentsAreOneLineInvalidArgument) {
  const std::vector<std::string> texts = {"press the button"};
  EXPECT_EQ(invalid_argument_of(texts, 257, {"<pad>"}),
            "Tokenizer::train_byte_level_bpe: vocab_size = 257: expected 258..2147483648 "
            "(2 added tokens + 256 byte symbols + merges)");
  EXPECT_EQ(invalid_argument_of(texts, 0, {"<pad>", "<unk>"}),
            "Tokenizer::train_byte_level_bpe: vocab_size = 0: expected 259..2147483648 "
            "(3 added tokens + 256 byte symbols + merges)");
  EXPECT_EQ(invalid_argument_of(texts, std::int64_t{1} << 32, {"<pad>"}),
            "Tokenizer::train_byte_level_bpe: vocab_size = 4294967296: expected 258..2147483648 "
            "(2 added tokens + 256 byte symbols + merges)");
  EXPECT_EQ(invalid_argument_of(texts, 300, {}),
            "Tokenizer::train_byte_level_bpe: special_tokens: expected at least one token (the first is the pad "
            "token), found none");
  EXPECT_EQ(invalid_argument_of(texts, 300, {"<pad>", ""}),
            "Tokenizer::train_byte_level_bpe: special_tokens[1]: expected a non-empty token, found \"\"");
  EXPECT_EQ(invalid_argument_of(texts, 300, {"<pad>", "<pad>"}),
            "Tokenizer::train_byte_level_bpe: special_tokens[1] = '<pad>': expected distinct tokens, repeats "
            "special_tokens[0]");
  EXPECT_EQ(invalid_argument_of(texts, 300, {"\n"}),
            "Tokenizer::train_byte_level_bpe: special_tokens[0]: expected a token other than \"\\n\" (always added, "
            "after the special tokens)");
  EXPECT_EQ(invalid_argument_of(texts, 300, {"<pad>", "a"}),
            "Tokenizer::train_byte_level_bpe: special_tokens[1] = 'a': expected a token other than a byte symbol's "
            "spelling");
  EXPECT_EQ(invalid_argument_of(texts, 300, {"<pad>", "\xff"}),
            "Tokenizer::train_byte_level_bpe: special_tokens[1]: expected valid UTF-8");
  // The smallest valid size, and no texts at all, are fine.
  EXPECT_EQ(Tokenizer::train_byte_level_bpe(texts, 258).vocab_size(), 258);
  EXPECT_EQ(Tokenizer::train_byte_level_bpe({}, 1000).vocab_size(), 258);
}

namespace {

// An independent encoder, written from the definitions (GPT-2's byte-to-unicode
// table and split pattern, BPE applied by merge rank as in GPT-2's encoder.py),
// reading only tokenizer.json. The split uses ASCII classes with every byte >= 0x80
// a letter, the approximation of \p{L} / \p{N} the reader documents.
const char* kPythonEncoder = R"PY(
import json, re, sys

def bytes_to_unicode():
    bs = list(range(ord("!"), ord("~") + 1)) + list(range(0xA1, 0xAC + 1)) + list(range(0xAE, 0xFF + 1))
    cs = bs[:]
    n = 0
    for b in range(256):
        if b not in bs:
            bs.append(b)
            cs.append(256 + n)
            n += 1
    return dict(zip(bs, [chr(c) for c in cs]))

SPLIT = re.compile(rb"'s|'t|'re|'ve|'m|'ll|'d| ?[A-Za-z\x80-\xff]+| ?[0-9]+| ?[^\sA-Za-z0-9\x80-\xff]+|\s+(?!\S)|\s+")

def bpe(word, ranks):
    word = list(word)
    while len(word) > 1:
        pairs = set(zip(word, word[1:]))
        best = min(pairs, key=lambda p: ranks.get(p, float("inf")))
        if best not in ranks:
            break
        out, i = [], 0
        while i < len(word):
            if i + 1 < len(word) and (word[i], word[i + 1]) == best:
                out.append(word[i] + word[i + 1])
                i += 2
            else:
                out.append(word[i])
                i += 1
        word = out
    return word

def main(tok_path, in_path, out_path):
    tok = json.load(open(tok_path, encoding="utf-8"))
    model = tok["model"]
    assert model["type"] == "BPE" and tok["pre_tokenizer"]["type"] == "ByteLevel"
    vocab = model["vocab"]
    ranks = {}
    for r, m in enumerate(model["merges"]):
        a, b = m.split(" ") if isinstance(m, str) else m
        ranks.setdefault((a, b), r)
    added = sorted(((a["content"].encode("utf-8"), a["id"]) for a in tok["added_tokens"]), key=lambda x: -len(x[0]))
    table = bytes_to_unicode()
    results = []
    for raw in json.load(open(in_path)):
        text = bytes(raw)
        ids, start, i = [], 0, 0
        def flush(end):
            for piece in SPLIT.findall(text[start:end]):
                for t in bpe([table[b] for b in piece], ranks):
                    ids.append(vocab[t])
        while i < len(text):
            for content, tid in added:
                if text.startswith(content, i):
                    flush(i)
                    ids.append(tid)
                    i += len(content)
                    start = i
                    break
            else:
                i += 1
        flush(len(text))
        results.append(ids)
    json.dump(results, open(out_path, "w"))

main(*sys.argv[1:4])
)PY";

}  // namespace

TEST(BpeTrainer, IndependentPythonEncoderGivesTheSameIds) {
  if (std::system(GUARD_SYSTEM_PYTHON " -c 'import json, re' 2>/dev/null") != 0)
    GTEST_SKIP() << GUARD_SYSTEM_PYTHON << " is not available";
  const auto corpus = instruction_corpus();
  // Trained with a lower vocab too, so that words are left in several pieces.
  for (const std::int64_t vocab : {std::int64_t{300}, std::int64_t{512}}) {
    const auto t = Tokenizer::train_byte_level_bpe(corpus, vocab, {"<pad>", "<|im_end|>"});
    const auto dir = tmp_dir("python_" + std::to_string(vocab));
    std::ofstream(dir + "/tokenizer.json") << t.to_json();
    std::ofstream(dir + "/encode.py") << kPythonEncoder;
    std::vector<std::string> strings;
    for (std::size_t i = 0; i < corpus.size(); i += 17) strings.push_back(corpus[i]);  // 30 training texts
    for (const auto& s : unseen_strings()) strings.push_back(s);                    // 20 unseen
    strings.push_back("put it<|im_end|>\n<pad>");
    ASSERT_GE(strings.size(), 50u);
    nlohmann::json in = nlohmann::json::array();
    for (const auto& s : strings) {
      nlohmann::json bytes = nlohmann::json::array();
      for (unsigned char c : s) bytes.push_back(static_cast<int>(c));
      in.push_back(bytes);
    }
    std::ofstream(dir + "/strings.json") << in.dump();
    const std::string cmd = std::string(GUARD_SYSTEM_PYTHON) + " " + dir + "/encode.py " + dir + "/tokenizer.json " +
                            dir + "/strings.json " + dir + "/ids.json";
    ASSERT_EQ(std::system(cmd.c_str()), 0) << cmd;
    std::ifstream f(dir + "/ids.json");
    const auto out = nlohmann::json::parse(f);
    ASSERT_EQ(out.size(), strings.size());
    std::size_t multi_piece = 0;
    for (std::size_t i = 0; i < strings.size(); ++i) {
      const auto cpp = t.encode(strings[i]);
      EXPECT_EQ(out[i].get<Ids>(), cpp) << "vocab " << vocab << ", string " << i << ": '" << strings[i] << "'";
      multi_piece += cpp.size() > 1;
    }
    EXPECT_GT(multi_piece, 40u);
  }
}
