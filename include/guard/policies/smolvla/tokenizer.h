// A Hugging Face tokenizer.json reader for the two model types SmolVLA needs:
// byte-level BPE (SmolVLM2's tokenizer) and WordLevel (the small simulated
// policy's). Added/special tokens are matched verbatim before the model runs.
//
// Pre-tokenisation: WordLevel splits like "Whitespace" (runs of word
// characters, runs of other non-space characters); byte-level BPE splits with
// GPT-2's pattern ('s 't 're 've 'm 'll 'd, ?letters, ?digits (single digits
// when the Digits pre-tokenizer asks for it), ?other, spaces), where every
// byte >= 0x80 counts as a letter (no Unicode tables: exact for ASCII text).
// No post-processor template is applied (SmolVLA's processor adds none).
#pragma once

#include <cstdint>
#include <map>
#include <string>
#include <unordered_map>
#include <utility>
#include <vector>

namespace guard {
namespace smolvla {

// Token ids and padding mask of a batch of one text, right-padded.
struct TokenizedText {
  std::vector<std::int64_t> ids;  // (max_length)
  std::vector<bool> mask;         // (max_length), true = real token
};

class Tokenizer {
 public:
  // Reads tokenizer.json; throws std::runtime_error naming the file and field.
  static Tokenizer from_file(const std::string& path);
  // Parses the JSON text of a tokenizer.json; `what` names it in errors.
  static Tokenizer from_json(const std::string& json_text, const std::string& what);

  // A WordLevel tokenizer over the words of `texts` (Whitespace split): ids
  // 0 [PAD], 1 [UNK], 2 "\n" (added token), then the words in sorted order.
  static Tokenizer build_word_level(const std::vector<std::string>& texts);
  // The tokenizer.json text of a WordLevel tokenizer (from_json reads it back).
  std::string to_json() const;

  // Token ids of text (no padding, no truncation).
  std::vector<std::int64_t> encode(const std::string& text) const;
  // SmolVLA's language input: task + "\n" when append_newline and the task
  // does not already end with "\n" (LeRobot's smolvla_new_line_processor),
  // truncated or right-padded with pad_id() to max_length.
  TokenizedText encode_task(const std::string& task, std::int64_t max_length, bool append_newline = true) const;

  // "BPE" or "WordLevel".
  const std::string& model_type() const { return type_; }
  // Number of ids (vocabulary plus added tokens).
  std::int64_t vocab_size() const;
  // The padding id: tokenizer.json's padding.pad_id, else an added token
  // named <pad>, [PAD] or <|im_end|>, else 0.
  std::int64_t pad_id() const { return pad_id_; }
  // The id of a token string, or -1.
  std::int64_t token_to_id(const std::string& token) const;
  // The token string of an id (vocabulary or added token), "" when unknown;
  // byte-level BPE tokens come back in their byte-to-unicode spelling.
  std::string id_to_token(std::int64_t id) const;

 private:
  std::vector<std::int64_t> encode_piece(const std::string& piece) const;
  std::vector<std::string> pre_tokenize(const std::string& text) const;

  std::string type_;
  std::unordered_map<std::string, std::int64_t> vocab_;
  std::map<std::pair<std::string, std::string>, std::int64_t> merge_rank_;
  std::vector<std::pair<std::string, std::int64_t>> added_;  // longest first
  std::int64_t unk_id_ = -1;
  std::int64_t pad_id_ = 0;
  std::int64_t max_id_ = -1;
  bool byte_level_ = false;
  bool individual_digits_ = false;
};

}  // namespace smolvla
}  // namespace guard
