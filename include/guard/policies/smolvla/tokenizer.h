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
//
// Training (train_byte_level_bpe): ids 0..k-1 are the special tokens (special
// added tokens; the first is the pad token, padding.pad_id), id k is "\n" (a
// non-special added token: encode_task's newline is one fixed id and decode
// keeps it), ids k+1..k+256 the bytes 0..255 in GPT-2's byte-to-unicode
// spelling, then one id per merge. Each text is split around the added tokens
// and pre-tokenised exactly as encode does, the words are counted, and the most
// frequent adjacent symbol pair (counted at every position of every word, times
// the word's count) is merged everywhere, left to right, until the vocabulary
// has vocab_size ids or no pair occurs at least twice. Ties go to the
// lexicographically smallest pair (left token, then right, as byte strings of
// their byte-to-unicode spelling). A merge whose result is already a token keeps
// that token's id. The result depends on the multiset of texts only (to_json is
// the same byte for byte run to run); there is no unk token (every byte has an id).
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
  // A byte-level BPE tokenizer of at most vocab_size ids learned from texts (see the top of this file);
  // std::invalid_argument when vocab_size < 257 + special tokens or > 2^31, or a special token is
  // empty, repeated, "\n", a byte symbol's spelling or not valid UTF-8.
  static Tokenizer train_byte_level_bpe(const std::vector<std::string>& texts, std::int64_t vocab_size,
                                        const std::vector<std::string>& special_tokens = {"<pad>"});
  // The tokenizer.json text (Hugging Face's layout, either model type); from_json reads it back to the same tokenizer.
  std::string to_json() const;

  // Token ids of text (no padding, no truncation).
  std::vector<std::int64_t> encode(const std::string& text) const;
  // SmolVLA's language input: task + "\n" when append_newline and the task
  // does not already end with "\n" (LeRobot's smolvla_new_line_processor),
  // truncated or right-padded with pad_id() to max_length.
  TokenizedText encode_task(const std::string& task, std::int64_t max_length, bool append_newline = true) const;
  // The text of ids; special added tokens are left out when skip_special. Byte-level
  // BPE: the tokens' byte-to-unicode spelling mapped back to bytes and concatenated
  // (added tokens verbatim; bytes that are not valid UTF-8 are returned as they are),
  // so decode(encode(t)) == t. WordLevel and other BPE: the tokens joined by single
  // spaces (Hugging Face's behaviour without a decoder; the original spacing is lost).
  // Throws std::invalid_argument naming an id that has no token.
  std::string decode(const std::vector<std::int64_t>& ids, bool skip_special = true) const;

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
  // An added token: its text, id and whether decode may skip it.
  struct AddedToken {
    std::string content;
    std::int64_t id;
    bool special;
  };
  // What an id stands for (decode, id_to_token).
  struct IdEntry {
    std::string token;
    bool added = false;
    bool special = false;
  };
  // A stretch of text between added tokens (added_id -1) or one added token.
  struct Segment {
    std::string text;
    std::int64_t added_id;
  };

  std::vector<std::int64_t> encode_piece(const std::string& piece) const;
  std::vector<std::string> pre_tokenize(const std::string& text) const;
  std::vector<Segment> split_added(const std::string& text) const;
  void index_ids();

  std::string type_;
  std::unordered_map<std::string, std::int64_t> vocab_;
  std::map<std::pair<std::string, std::string>, std::int64_t> merge_rank_;
  std::vector<AddedToken> added_;                       // longest first
  std::unordered_map<std::int64_t, IdEntry> id_entry_;  // an added token first, else the smallest spelling
  std::int64_t unk_id_ = -1;
  std::int64_t pad_id_ = 0;
  std::int64_t max_id_ = -1;
  bool byte_level_ = false;
  bool individual_digits_ = false;
};

}  // namespace smolvla
}  // namespace guard
