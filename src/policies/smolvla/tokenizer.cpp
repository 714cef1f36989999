#include "guard/policies/smolvla/tokenizer.h"

#include <nlohmann/json.hpp>

#include <algorithm>
#include <climits>
#include <optional>
#include <sstream>
#include <stdexcept>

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
      t.added_.emplace_back(content, id);
      t.vocab_[content] = id;
      t.max_id_ = std::max(t.max_id_, id);
    }
  // no token at all: nothing to encode into, and no id a padded sequence could use
  if (t.vocab_.empty()) fail(what, "model.vocab: expected at least one token (or added_tokens), found none");
  std::sort(t.added_.begin(), t.added_.end(), [](const auto& x, const auto& y) { return x.first.size() > y.first.size(); });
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
  return t;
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

std::string Tokenizer::to_json() const {
  if (type_ != "WordLevel") throw std::runtime_error("tokenizer: to_json writes WordLevel tokenizers only");
  json vocab = json::object();
  for (const auto& kv : vocab_) vocab[kv.first] = kv.second;
  json added = json::array();
  for (const auto& a : added_) added.push_back({{"id", a.second}, {"content", a.first}, {"special", true}});
  std::string unk;
  for (const auto& kv : vocab_)
    if (kv.second == unk_id_) unk = kv.first;
  json j = {{"version", "1.0"},
            {"added_tokens", added},
            {"pre_tokenizer", {{"type", "Whitespace"}}},
            {"padding", {{"pad_id", pad_id_}}},
            {"model", {{"type", "WordLevel"}, {"vocab", vocab}, {"unk_token", unk}}}};
  return j.dump(2);
}

std::int64_t Tokenizer::vocab_size() const { return max_id_ + 1; }  // ids are at most kMaxTokenId

std::string Tokenizer::id_to_token(std::int64_t id) const {
  for (const auto& a : added_)
    if (a.second == id) return a.first;
  for (const auto& kv : vocab_)
    if (kv.second == id) return kv.first;
  return "";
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

std::vector<std::int64_t> Tokenizer::encode(const std::string& text) const {
  std::vector<std::int64_t> out;
  // Split around added tokens (longest match first), then pre-tokenise and encode the rest.
  std::size_t start = 0, i = 0;
  auto flush = [&](std::size_t end) {
    if (end <= start) return;
    for (const auto& p : pre_tokenize(text.substr(start, end - start)))
      for (auto id : encode_piece(p)) out.push_back(id);
  };
  while (i < text.size()) {
    bool hit = false;
    for (const auto& a : added_)
      if (text.compare(i, a.first.size(), a.first) == 0) {
        flush(i);
        out.push_back(a.second);
        i += a.first.size();
        start = i;
        hit = true;
        break;
      }
    if (!hit) ++i;
  }
  flush(text.size());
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
