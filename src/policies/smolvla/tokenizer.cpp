#include "guard/policies/smolvla/tokenizer.h"

#include <nlohmann/json.hpp>

#include <algorithm>
#include <climits>
#include <optional>
#include <queue>
#include <sstream>
#include <stdexcept>
#include <tuple>

#include "policies/smolvla/json_fields.h"

namespace guard {
namespace smolvla {

using json = nlohmann::json;
using json_fields::Field;

namespace {

[[noreturn]] void fail(const std::string& what, const std::string& msg) { throw std::runtime_error(what + ": " + msg); }

// GPT-2's reversible byte -> unicode-codepoint table, as UTF-8 strings.
const std::vector<std::string>& byte_to_unicode() {
  static const std::vector<std::string> table = [] {
    std::vector<int> cps(256, -1);
    int n = 0;
    for (int b = 0; b < 256; ++b) {
      const bool printable = (b >= '!' && b <= '~') || (b >= 0xA1 && b <= 0xAC) || (b >= 0xAE && b <= 0xFF);
      cps[b] = printable ? b : 256 + n++;
    }
    std::vector<std::string> out(256);
    for (int b = 0; b < 256; ++b) {
      const int cp = cps[b];
      std::string s;
      if (cp < 0x80) {
        s.push_back(static_cast<char>(cp));
      } else {
        s.push_back(static_cast<char>(0xC0 | (cp >> 6)));
        s.push_back(static_cast<char>(0x80 | (cp & 0x3F)));
      }
      out[b] = s;
    }
    return out;
  }();
  return table;
}

// The inverse of byte_to_unicode: code-point string -> byte.
const std::unordered_map<std::string, unsigned char>& unicode_to_byte() {
  static const std::unordered_map<std::string, unsigned char> table = [] {
    std::unordered_map<std::string, unsigned char> m;
    for (int b = 0; b < 256; ++b)
      m.emplace(byte_to_unicode()[static_cast<std::size_t>(b)], static_cast<unsigned char>(b));
    return m;
  }();
  return table;
}

// Splits a UTF-8 string into code-point strings.
std::vector<std::string> utf8_chars(const std::string& s) {
  std::vector<std::string> out;
  for (std::size_t i = 0; i < s.size();) {
    const auto c = static_cast<unsigned char>(s[i]);
    const std::size_t n = c < 0x80 ? 1 : (c >> 5) == 6 ? 2 : (c >> 4) == 14 ? 3 : (c >> 3) == 30 ? 4 : 1;
    out.push_back(s.substr(i, n));
    i += n;
  }
  return out;
}

bool is_space(unsigned char c) { return c == ' ' || c == '\t' || c == '\n' || c == '\r' || c == '\v' || c == '\f'; }
bool is_digit(unsigned char c) { return c >= '0' && c <= '9'; }
bool is_letter(unsigned char c) { return (c >= 'a' && c <= 'z') || (c >= 'A' && c <= 'Z') || c >= 0x80; }
bool is_word(unsigned char c) { return is_letter(c) || is_digit(c) || c == '_'; }

}  // namespace

Tokenizer Tokenizer::from_file(const std::string& path) {
  return from_json(json_fields::read_text_file(path), path);  // a FIFO or directory is refused before open()
}

namespace {

// Token ids: non-negative and small enough that vocab_size() = max id + 1 and
// an embedding of that many rows stay far from overflow.
constexpr std::int64_t kMaxTokenId = (std::int64_t{1} << 31) - 1;

// The pre-tokenizer (or one inside a Sequence) of the given type, or null.
std::optional<Field> find_pre_tokenizer(const Field& pt, const std::string& type) {
  if (pt.is_null()) return std::nullopt;
  pt.require_object();
  if (pt.str_or("type", "") == type) return pt;
  if (pt.has("pretokenizers"))
    for (const auto& p : pt.at("pretokenizers").elements())
      if (auto r = find_pre_tokenizer(p, type)) return r;
  return std::nullopt;
}

}  // namespace

Tokenizer Tokenizer::from_json(const std::string& text, const std::string& what) {
  const json j = json_fields::parse_json(text, what);
  const Field root(j, what);
  root.require_object();
  const Field m = root.at("model", "an object").require_object();
  Tokenizer t;
  t.type_ = m.str_or("type", "");
  if (t.type_ != "BPE" && t.type_ != "WordLevel")
    fail(what, "model.type = '" + t.type_ + "', expected \"BPE\" or \"WordLevel\"");
  for (const auto& v : m.at("vocab", "an object of token -> id").items()) {
    if (!v.second.value().is_number_integer()) fail(what, "model.vocab['" + v.first + "'] is not an integer id");
    const auto id = v.second.int64(0, kMaxTokenId);
    t.vocab_[v.first] = id;
    t.max_id_ = std::max(t.max_id_, id);
  }
  if (t.type_ == "BPE") {
    std::int64_t rank = 0;
    for (const auto& mg : m.at("merges", "an array of merges").require_array().elements()) {
      std::string a, b;
      if (mg.value().is_string()) {
        const auto s = mg.str();
        const auto sp = s.find(' ');
        if (sp == std::string::npos) fail(what, "model.merges entry '" + s + "' is not \"a b\"");
        a = s.substr(0, sp);
        b = s.substr(sp + 1);
      } else if (mg.value().is_array() && mg.value().size() == 2) {
        const auto pair = mg.elements();
        a = pair[0].str();
        b = pair[1].str();
      } else {
        mg.fail("\"a b\" or [a, b]");
      }
      t.merge_rank_.emplace(std::make_pair(a, b), rank++);
    }
  }
  const json null_json;
  const Field pre = root.has("pre_tokenizer") ? root.at("pre_tokenizer") : Field(null_json, what, "pre_tokenizer");
  // The decoder is optional (absent or null in valid files); only its type is read.
  std::string decoder_type;
  if (root.has("decoder")) decoder_type = root.at("decoder").require_object().str_or("type", "");
  t.byte_level_ = t.type_ == "BPE" && (find_pre_tokenizer(pre, "ByteLevel").has_value() || decoder_type == "ByteLevel");
  if (auto d = find_pre_tokenizer(pre, "Digits")) t.individual_digits_ = d->bool_or("individual_digits", false);
  if (root.has("added_tokens"))
    for (const auto& a : root.at("added_tokens").require_array().elements()) {
      a.require_object();
      const auto content = a.str_or("content", "");
      const auto id = a.int64_or("id", -1, 0, kMaxTokenId);
      if (content.empty() || id < 0) fail(what, a.path() + " " + a.value().dump(-1, ' ', false, json::error_handler_t::replace) +
                                                    " lacks content or id");
      // one id per added content: a second entry with another id would encode as one of them
      // and write back as the other (a round trip that changes the encoding; fuzz finding)
      for (const auto& prev : t.added_)
        if (prev.content == content && prev.id != id)
          fail(what, a.path() + ": content " + json(content).dump(-1, ' ', false, json::error_handler_t::replace) +
                         " is already an added token with id " + std::to_string(prev.id) + ", found id " + std::to_string(id));
      t.added_.push_back({content, id, a.bool_or("special", false)});  // Hugging Face's default: not special
      t.vocab_[content] = id;
      t.max_id_ = std::max(t.max_id_, id);
    }
  // no token at all: nothing to encode into, and no id a padded sequence could use
  if (t.vocab_.empty()) fail(what, "model.vocab: expected at least one token (or added_tokens), found none");
  std::stable_sort(t.added_.begin(), t.added_.end(),
                   [](const AddedToken& x, const AddedToken& y) { return x.content.size() > y.content.size(); });
  const std::string unk = m.str_or("unk_token", "");
  if (!unk.empty()) t.unk_id_ = t.token_to_id(unk);
  t.pad_id_ = 0;
  if (root.has("padding") && root.at("padding").require_object().has("pad_id")) {
    t.pad_id_ = root.at("padding").at("pad_id").int64(0, kMaxTokenId);
    // padded sequences index the embedding table with it
    if (t.pad_id_ > t.max_id_)
      fail(what, "padding.pad_id: expected an id of the vocabulary (0.." + std::to_string(t.max_id_) + "), found " +
                     std::to_string(t.pad_id_));
  } else {
    for (const char* name : {"<pad>", "[PAD]", "<|im_end|>"})
      if (t.token_to_id(name) >= 0) {
        t.pad_id_ = t.token_to_id(name);
        break;
      }
  }
  t.index_ids();
  return t;
}

void Tokenizer::index_ids() {
  id_entry_.clear();
  // An id shared by added tokens keeps the longest (added_ order); by vocabulary tokens only, the smallest spelling.
  for (const auto& a : added_) id_entry_.emplace(a.id, IdEntry{a.content, true, a.special});
  for (const auto& kv : vocab_) {
    auto it = id_entry_.find(kv.second);
    if (it == id_entry_.end()) id_entry_.emplace(kv.second, IdEntry{kv.first, false, false});
    else if (!it->second.added && kv.first < it->second.token) it->second.token = kv.first;
  }
}

Tokenizer Tokenizer::build_word_level(const std::vector<std::string>& texts) {
  Tokenizer t;
  t.type_ = "WordLevel";
  std::vector<std::string> words;
  for (const auto& text : texts)
    for (const auto& w : t.pre_tokenize(text)) words.push_back(w);
  std::sort(words.begin(), words.end());
  words.erase(std::unique(words.begin(), words.end()), words.end());
  json j = {{"version", "1.0"},
            {"added_tokens", json::array({{{"id", 0}, {"content", "[PAD]"}, {"special", true}},
                                          {{"id", 2}, {"content", "\n"}, {"special", true}}})},
            {"pre_tokenizer", {{"type", "Whitespace"}}},
            {"padding", {{"pad_id", 0}, {"pad_token", "[PAD]"}}}};
  json vocab = {{"[PAD]", 0}, {"[UNK]", 1}, {"\n", 2}};
  std::int64_t id = 3;
  for (const auto& w : words)
    if (!vocab.contains(w)) vocab[w] = id++;
  j["model"] = {{"type", "WordLevel"}, {"vocab", vocab}, {"unk_token", "[UNK]"}};
  return from_json(j.dump(), "build_word_level");
}

namespace {

// True when s is valid UTF-8 (what a JSON string can hold).
bool valid_utf8(const std::string& s) {
  try {
    (void)json(s).dump();
    return true;
  } catch (const json::exception&) {
    return false;
  }
}

}  // namespace

Tokenizer Tokenizer::train_byte_level_bpe(const std::vector<std::string>& texts, std::int64_t vocab_size,
                                          const std::vector<std::string>& special_tokens) {
  auto bad = [](const std::string& msg) { throw std::invalid_argument("Tokenizer::train_byte_level_bpe: " + msg); };
  const auto& b2u = byte_to_unicode();
  if (special_tokens.empty())
    bad("special_tokens: expected at least one token (the first is the pad token), found none");
  for (std::size_t i = 0; i < special_tokens.size(); ++i) {
    const auto& s = special_tokens[i];
    const std::string name = "special_tokens[" + std::to_string(i) + "]";
    if (s.empty()) bad(name + ": expected a non-empty token, found \"\"");
    if (!valid_utf8(s)) bad(name + ": expected valid UTF-8");
    if (s == "\n") bad(name + ": expected a token other than \"\\n\" (always added, after the special tokens)");
    if (std::find(b2u.begin(), b2u.end(), s) != b2u.end())
      bad(name + " = '" + s + "': expected a token other than a byte symbol's spelling");
    for (std::size_t j = 0; j < i; ++j)
      if (special_tokens[j] == s)
        bad(name + " = '" + s + "': expected distinct tokens, repeats special_tokens[" + std::to_string(j) + "]");
  }
  const auto n_added = static_cast<std::int64_t>(special_tokens.size()) + 1;
  const std::int64_t base = n_added + 256;
  if (vocab_size < base || vocab_size > kMaxTokenId + 1)
    bad("vocab_size = " + std::to_string(vocab_size) + ": expected " + std::to_string(base) + ".." +
        std::to_string(kMaxTokenId + 1) + " (" + std::to_string(n_added) +
        " added tokens + 256 byte symbols + merges)");

  // The alphabet: added tokens, then the bytes.
  Tokenizer t;
  t.type_ = "BPE";
  t.byte_level_ = true;
  std::int64_t next_id = 0;
  for (const auto& s : special_tokens) t.added_.push_back({s, next_id++, true});
  t.added_.push_back({"\n", next_id++, false});
  for (const auto& a : t.added_) t.vocab_[a.content] = a.id;
  std::stable_sort(t.added_.begin(), t.added_.end(),
                   [](const AddedToken& x, const AddedToken& y) { return x.content.size() > y.content.size(); });
  for (int b = 0; b < 256; ++b) t.vocab_[b2u[static_cast<std::size_t>(b)]] = next_id++;

  // Word counts, with encode's split around added tokens and its pre-tokenizer.
  std::map<std::string, std::int64_t> counts;
  for (const auto& text : texts)
    for (const auto& seg : t.split_added(text))
      if (seg.added_id < 0)
        for (const auto& w : t.pre_tokenize(seg.text)) ++counts[w];

  // Symbols (ints, one per spelling) and the words as symbol sequences.
  std::vector<std::string> sym_str(b2u.begin(), b2u.end());
  std::unordered_map<std::string, int> sym_of;
  for (int b = 0; b < 256; ++b) sym_of.emplace(sym_str[static_cast<std::size_t>(b)], b);
  std::vector<std::vector<int>> words;
  std::vector<std::int64_t> freq;
  for (const auto& kv : counts) {
    std::vector<int> seq;
    for (unsigned char c : kv.first) seq.push_back(c);
    words.push_back(std::move(seq));
    freq.push_back(kv.second);
  }
  using Key = std::uint64_t;
  auto key = [](int a, int b) { return (static_cast<Key>(a) << 32) | static_cast<Key>(static_cast<std::uint32_t>(b)); };
  std::unordered_map<Key, std::int64_t> pair_count;
  std::unordered_map<Key, std::vector<std::size_t>> where;  // words that (may) hold the pair
  for (std::size_t w = 0; w < words.size(); ++w)
    for (std::size_t i = 0; i + 1 < words[w].size(); ++i) {
      const Key k = key(words[w][i], words[w][i + 1]);
      pair_count[k] += freq[w];
      where[k].push_back(w);
    }
  // Highest count first; ties: the smallest (left, right) spelling. Stale entries are skipped on pop.
  struct Cand {
    std::int64_t count;
    int a, b;
  };
  auto worse = [&sym_str](const Cand& x, const Cand& y) {
    if (x.count != y.count) return x.count < y.count;
    const auto& xa = sym_str[static_cast<std::size_t>(x.a)];
    const auto& ya = sym_str[static_cast<std::size_t>(y.a)];
    if (xa != ya) return xa > ya;
    return sym_str[static_cast<std::size_t>(x.b)] > sym_str[static_cast<std::size_t>(y.b)];
  };
  std::priority_queue<Cand, std::vector<Cand>, decltype(worse)> heap(worse);
  for (const auto& kv : pair_count)
    heap.push({kv.second, static_cast<int>(kv.first >> 32), static_cast<int>(kv.first & 0xFFFFFFFFu)});

  std::int64_t rank = 0;
  std::vector<Key> touched;
  while (next_id < vocab_size && !heap.empty()) {
    const Cand top = heap.top();
    heap.pop();
    const Key k = key(top.a, top.b);
    const auto pc = pair_count.find(k);
    if (pc == pair_count.end() || pc->second != top.count) continue;  // stale
    if (top.count < 2) break;                                         // no pair occurs twice
    const std::string left = sym_str[static_cast<std::size_t>(top.a)];  // copies: sym_str may grow below
    const std::string right = sym_str[static_cast<std::size_t>(top.b)];
    t.merge_rank_.emplace(std::make_pair(left, right), rank++);
    const std::string merged = left + right;
    int m;
    if (auto it = sym_of.find(merged); it != sym_of.end()) {
      m = it->second;
    } else {
      m = static_cast<int>(sym_str.size());
      sym_str.push_back(merged);
      sym_of.emplace(merged, m);
    }
    if (t.vocab_.emplace(merged, next_id).second) ++next_id;  // an existing spelling keeps its id
    std::vector<std::size_t> ws = std::move(where[k]);
    where.erase(k);
    std::sort(ws.begin(), ws.end());
    ws.erase(std::unique(ws.begin(), ws.end()), ws.end());
    touched.clear();
    for (const auto w : ws) {
      auto& seq = words[w];
      std::vector<int> out;
      out.reserve(seq.size());
      for (std::size_t i = 0; i < seq.size();) {
        if (i + 1 < seq.size() && seq[i] == top.a && seq[i + 1] == top.b) {
          out.push_back(m);
          i += 2;
        } else {
          out.push_back(seq[i++]);
        }
      }
      if (out.size() == seq.size()) continue;  // the pair is no longer in this word
      for (std::size_t i = 0; i + 1 < seq.size(); ++i) {
        const Key q = key(seq[i], seq[i + 1]);
        pair_count[q] -= freq[w];
        touched.push_back(q);
      }
      for (std::size_t i = 0; i + 1 < out.size(); ++i) {
        const Key q = key(out[i], out[i + 1]);
        pair_count[q] += freq[w];
        where[q].push_back(w);
        touched.push_back(q);
      }
      seq = std::move(out);
    }
    std::sort(touched.begin(), touched.end());
    touched.erase(std::unique(touched.begin(), touched.end()), touched.end());
    for (const Key q : touched) {
      const auto it = pair_count.find(q);
      if (it->second <= 0) pair_count.erase(it);
      else heap.push({it->second, static_cast<int>(q >> 32), static_cast<int>(q & 0xFFFFFFFFu)});
    }
  }
  t.max_id_ = next_id - 1;
  t.pad_id_ = 0;  // the first special token
  t.index_ids();
  // Through the writer and the reader: the result is exactly what from_json makes of to_json.
  return from_json(t.to_json(), "train_byte_level_bpe");
}

std::string Tokenizer::to_json() const {
  if (type_ != "BPE" && type_ != "WordLevel") throw std::runtime_error("tokenizer: to_json: no tokenizer loaded");
  json vocab = json::object();
  for (const auto& kv : vocab_) vocab[kv.first] = kv.second;
  std::vector<const AddedToken*> by_id;
  for (const auto& a : added_) by_id.push_back(&a);
  std::sort(by_id.begin(), by_id.end(),
            [](const AddedToken* x, const AddedToken* y) {
              return std::tie(x->id, x->content) < std::tie(y->id, y->content);
            });
  json added = json::array();
  for (const auto* a : by_id)
    added.push_back({{"id", a->id},
                     {"content", a->content},
                     {"single_word", false},
                     {"lstrip", false},
                     {"rstrip", false},
                     {"normalized", false},
                     {"special", a->special}});
  // The reader's split: GPT-2's (ByteLevel) or Whitespace, optionally after single digits.
  auto byte_level = [](bool add_prefix_space) {
    return json{
        {"type", "ByteLevel"}, {"add_prefix_space", add_prefix_space}, {"trim_offsets", true}, {"use_regex", true}};
  };
  json split = byte_level_ ? byte_level(false) : json{{"type", "Whitespace"}};
  json pre = split;
  if (individual_digits_)
    pre = {{"type", "Sequence"},
           {"pretokenizers", json::array({json{{"type", "Digits"}, {"individual_digits", true}}, split})}};
  json decoder = nullptr;
  if (byte_level_) decoder = byte_level(true);  // Hugging Face's ByteLevel decoder ignores the flags
  json model = {{"type", type_}, {"vocab", vocab}};
  if (type_ == "BPE") {
    std::vector<std::pair<std::int64_t, const std::pair<std::string, std::string>*>> ranked;
    bool spaced = false;  // "a b" strings are ambiguous when a part holds a space: then [a, b] pairs
    for (const auto& kv : merge_rank_) {
      ranked.emplace_back(kv.second, &kv.first);
      spaced = spaced || kv.first.first.find(' ') != std::string::npos ||
               kv.first.second.find(' ') != std::string::npos;
    }
    std::sort(ranked.begin(), ranked.end());
    json merges = json::array();
    for (const auto& r : ranked)
      merges.push_back(spaced ? json::array({r.second->first, r.second->second})
                              : json(r.second->first + " " + r.second->second));
    model["merges"] = merges;
    model["unk_token"] = unk_id_ >= 0 ? json(id_to_token(unk_id_)) : json(nullptr);
    model["dropout"] = nullptr;
    model["continuing_subword_prefix"] = nullptr;
    model["end_of_word_suffix"] = nullptr;
    model["fuse_unk"] = false;
    model["byte_fallback"] = false;
    model["ignore_merges"] = false;
  } else {
    model["unk_token"] = unk_id_ >= 0 ? id_to_token(unk_id_) : "";
  }
  json j = {{"version", "1.0"},
            {"truncation", nullptr},
            {"padding",
             {{"strategy", "BatchLongest"},
              {"direction", "Right"},
              {"pad_to_multiple_of", nullptr},
              {"pad_id", pad_id_},
              {"pad_type_id", 0},
              {"pad_token", id_to_token(pad_id_)}}},
            {"added_tokens", added},
            {"normalizer", nullptr},
            {"pre_tokenizer", pre},
            {"post_processor", nullptr},
            {"decoder", decoder},
            {"model", model}};
  try {
    return j.dump(2);
  } catch (const json::exception&) {  // a token that is not valid UTF-8 cannot be a JSON string
    throw std::runtime_error("tokenizer: to_json: a token is not valid UTF-8");
  }
}

std::int64_t Tokenizer::vocab_size() const { return max_id_ + 1; }  // ids are at most kMaxTokenId

std::string Tokenizer::id_to_token(std::int64_t id) const {
  auto it = id_entry_.find(id);
  return it == id_entry_.end() ? "" : it->second.token;
}

std::int64_t Tokenizer::token_to_id(const std::string& token) const {
  auto it = vocab_.find(token);
  return it == vocab_.end() ? -1 : it->second;
}

std::vector<std::string> Tokenizer::pre_tokenize(const std::string& s) const {
  std::vector<std::string> out;
  const std::size_t n = s.size();
  auto u = [&](std::size_t i) { return static_cast<unsigned char>(s[i]); };
  std::size_t i = 0;
  if (!byte_level_) {  // "Whitespace": \w+ | [^\w\s]+
    while (i < n) {
      if (is_space(u(i))) { ++i; continue; }
      std::size_t j = i;
      const bool word = is_word(u(i));
      while (j < n && !is_space(u(j)) && is_word(u(j)) == word) ++j;
      out.push_back(s.substr(i, j - i));
      i = j;
    }
    return out;
  }
  while (i < n) {
    // contractions
    if (s[i] == '\'' && i + 1 < n) {
      bool matched = false;
      for (const char* c : {"re", "ve", "ll", "s", "t", "m", "d"}) {
        const std::size_t len = std::char_traits<char>::length(c);
        if (s.compare(i + 1, len, c) == 0) {
          out.push_back(s.substr(i, len + 1));
          i += len + 1;
          matched = true;
          break;
        }
      }
      if (matched) continue;
    }
    std::size_t j = i;
    const bool lead_space = s[i] == ' ' && i + 1 < n && !is_space(u(i + 1));
    std::size_t k = lead_space ? i + 1 : i;
    if (is_letter(u(k))) {
      j = k;
      while (j < n && is_letter(u(j))) ++j;
    } else if (is_digit(u(k))) {
      j = k + 1;
      if (!individual_digits_)
        while (j < n && is_digit(u(j))) ++j;
    } else if (!is_space(u(k))) {
      j = k;
      while (j < n && !is_space(u(j)) && !is_letter(u(j)) && !is_digit(u(j))) ++j;
    } else {
      // whitespace run: \s+(?!\S) keeps the last space for the next word
      j = i;
      while (j < n && is_space(u(j))) ++j;
      if (j < n && j - i > 1) --j;
    }
    out.push_back(s.substr(i, j - i));
    i = j;
  }
  return out;
}

std::vector<std::int64_t> Tokenizer::encode_piece(const std::string& piece) const {
  std::vector<std::int64_t> out;
  if (type_ == "WordLevel") {
    const auto id = token_to_id(piece);
    if (id >= 0) out.push_back(id);
    else if (unk_id_ >= 0) out.push_back(unk_id_);
    else throw std::runtime_error("tokenizer: '" + piece + "' is not in the vocabulary and there is no unk_token");
    return out;
  }
  std::vector<std::string> sym;
  if (byte_level_) {
    for (unsigned char c : piece) sym.push_back(byte_to_unicode()[c]);
  } else {
    sym = utf8_chars(piece);
  }
  while (sym.size() > 1) {
    std::int64_t best = LLONG_MAX;
    std::size_t at = 0;
    for (std::size_t i = 0; i + 1 < sym.size(); ++i) {
      auto it = merge_rank_.find({sym[i], sym[i + 1]});
      if (it != merge_rank_.end() && it->second < best) {
        best = it->second;
        at = i;
      }
    }
    if (best == LLONG_MAX) break;
    sym[at] += sym[at + 1];
    sym.erase(sym.begin() + static_cast<std::ptrdiff_t>(at) + 1);
  }
  for (const auto& s : sym) {
    const auto id = token_to_id(s);
    if (id >= 0) out.push_back(id);
    else if (unk_id_ >= 0) out.push_back(unk_id_);
    else throw std::runtime_error("tokenizer: symbol '" + s + "' has no id and there is no unk_token");
  }
  return out;
}

std::vector<Tokenizer::Segment> Tokenizer::split_added(const std::string& text) const {
  // Added tokens match anywhere, the longest first.
  std::vector<Segment> out;
  std::size_t start = 0, i = 0;
  auto flush = [&](std::size_t end) {
    if (end > start) out.push_back({text.substr(start, end - start), -1});
  };
  while (i < text.size()) {
    bool hit = false;
    for (const auto& a : added_)
      if (text.compare(i, a.content.size(), a.content) == 0) {
        flush(i);
        out.push_back({a.content, a.id});
        i += a.content.size();
        start = i;
        hit = true;
        break;
      }
    if (!hit) ++i;
  }
  flush(text.size());
  return out;
}

std::vector<std::int64_t> Tokenizer::encode(const std::string& text) const {
  // Split around added tokens, then pre-tokenise and encode the rest.
  std::vector<std::int64_t> out;
  for (const auto& seg : split_added(text)) {
    if (seg.added_id >= 0) {
      out.push_back(seg.added_id);
      continue;
    }
    for (const auto& p : pre_tokenize(seg.text))
      for (auto id : encode_piece(p)) out.push_back(id);
  }
  return out;
}

std::string Tokenizer::decode(const std::vector<std::int64_t>& ids, bool skip_special) const {
  std::string out;
  bool first = true;
  for (const auto id : ids) {
    const auto it = id_entry_.find(id);
    if (it == id_entry_.end())
      throw std::invalid_argument("Tokenizer::decode: id " + std::to_string(id) +
                                  ": expected an id with a token (vocab_size " + std::to_string(vocab_size()) + ")");
    const IdEntry& e = it->second;
    if (e.added && e.special && skip_special) continue;
    if (!byte_level_) {  // no byte-level decoder: Hugging Face joins the tokens with spaces
      if (!first) out += ' ';
      out += e.token;
      first = false;
      continue;
    }
    if (e.added) {
      out += e.token;  // added tokens are raw text
      continue;
    }
    // ByteLevel decoder: every code point back to its byte; a token with a code point
    // outside the table stays as it is (as in Hugging Face's decoder).
    std::string bytes;
    bool mapped = true;
    for (const auto& c : utf8_chars(e.token)) {
      const auto b = unicode_to_byte().find(c);
      if (b == unicode_to_byte().end()) {
        mapped = false;
        break;
      }
      bytes.push_back(static_cast<char>(b->second));
    }
    out += mapped ? bytes : e.token;
  }
  return out;
}

TokenizedText Tokenizer::encode_task(const std::string& task, std::int64_t max_length, bool append_newline) const {
  // LeRobot's smolvla_new_line_processor: "\n" only when the task does not end with one.
  const bool add = append_newline && (task.empty() || task.back() != '\n');
  auto ids = encode(add ? task + "\n" : task);
  TokenizedText out;
  const auto L = static_cast<std::size_t>(max_length);
  if (ids.size() > L) ids.resize(L);
  out.ids = ids;
  out.mask.assign(ids.size(), true);
  out.ids.resize(L, pad_id_);
  out.mask.resize(L, false);
  return out;
}

}  // namespace smolvla
}  // namespace guard
