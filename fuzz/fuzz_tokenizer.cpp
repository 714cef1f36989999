// libFuzzer target: the tokenizer.json parser (src/policies/smolvla/tokenizer.cpp,
// torch-free, compiled into this binary on its own).
//
// The input is the JSON text. After a successful load, strings derived from the
// input (its own bytes, the vocabulary's words, a fixed task) are encoded.
// Findings (abort):
//   * any exception other than std::runtime_error (the documented type of
//     from_json and of encode's "no unk_token" error), e.g. a raw
//     nlohmann::json type_error;
//   * an encoded id outside [0, vocab_size()), or a pad_id() outside it;
//   * encode_task not returning exactly max_length ids and mask entries;
//   * a WordLevel tokenizer whose to_json() does not load back to the same ids;
//   * crashes, ASan/UBSan reports, leaks, timeouts (libFuzzer -timeout).
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <exception>
#include <stdexcept>
#include <string>
#include <vector>

#include "guard/policies/smolvla/tokenizer.h"

namespace {

using guard::smolvla::Tokenizer;

[[noreturn]] void finding(const std::string& what) {
  std::fprintf(stderr, "fuzz_tokenizer: FINDING: %s\n", what.c_str());
  std::fflush(stderr);
  std::abort();
}

// Runs f; true on success, false on std::runtime_error; anything else is a finding.
template <class F>
bool run(const char* entry, F&& f) {
  try {
    f();
    return true;
  } catch (const std::runtime_error&) {
    return false;
  } catch (const std::exception& e) {
    finding(std::string(entry) + " threw a non-runtime_error exception: " + e.what());
  } catch (...) {
    finding(std::string(entry) + " threw a non-std exception");
  }
}

void check_ids(const Tokenizer& t, const std::vector<std::int64_t>& ids, const std::string& text) {
  const std::int64_t v = t.vocab_size();
  for (auto id : ids)
    if (id < 0 || id >= v)
      finding("encode(" + std::to_string(text.size()) + " bytes) gave id " + std::to_string(id) +
              " outside [0, vocab_size = " + std::to_string(v) + ")");
}

}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  const std::string text(reinterpret_cast<const char*>(data), size);
  Tokenizer t;
  if (!run("Tokenizer::from_json", [&] { t = Tokenizer::from_json(text, "fuzz"); })) return 0;

  const std::int64_t v = t.vocab_size();
  if (v < 0) finding("vocab_size() = " + std::to_string(v) + " is negative");
  if (t.model_type() != "BPE" && t.model_type() != "WordLevel") finding("model_type() = '" + t.model_type() + "'");

  // Strings to encode: a fixed task, the input itself, its two halves, and the
  // first vocabulary words glued together.
  std::vector<std::string> probes = {"pick up the red cube and place it in the bowl", text, text.substr(0, size / 2),
                                     text.substr(size / 2)};
  std::string words;
  for (std::int64_t id = 0; id < 8 && id < v; ++id) words += t.id_to_token(id) + (id % 2 ? " " : "");
  probes.push_back(words);
  for (const auto& p : probes) {
    std::vector<std::int64_t> ids;
    if (run("Tokenizer::encode", [&] { ids = t.encode(p); })) check_ids(t, ids, p);
  }
  if (v > 0 && (t.pad_id() < 0 || t.pad_id() >= v))
    finding("pad_id() = " + std::to_string(t.pad_id()) + " outside [0, vocab_size = " + std::to_string(v) + ")");
  guard::smolvla::TokenizedText tt;
  if (run("Tokenizer::encode_task", [&] { tt = t.encode_task(probes[0], 16); })) {
    if (tt.ids.size() != 16 || tt.mask.size() != 16) finding("encode_task did not give 16 ids and mask entries");
    check_ids(t, tt.ids, probes[0]);
  }

  // WordLevel tokenizers serialise; the copy must encode identically.
  if (t.model_type() == "WordLevel") {
    std::string json;
    if (!run("Tokenizer::to_json", [&] { json = t.to_json(); })) finding("to_json failed on a WordLevel tokenizer");
    Tokenizer back;
    if (!run("Tokenizer::from_json (round trip)", [&] { back = Tokenizer::from_json(json, "again"); }))
      finding("to_json() output does not load back");
    for (const auto& p : probes) {
      std::vector<std::int64_t> a, b;
      const bool ok_a = run("Tokenizer::encode", [&] { a = t.encode(p); });
      const bool ok_b = run("Tokenizer::encode (round trip)", [&] { b = back.encode(p); });
      if (ok_a != ok_b || a != b) finding("a WordLevel tokenizer encodes differently after to_json/from_json");
    }
  }
  return 0;
}
