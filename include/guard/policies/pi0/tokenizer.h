// Pi0's language tokens: the PaliGemma sentencepiece tokenizer (Debian's
// libsentencepiece), applied as openpi / LeRobot do: [<bos>] + encode(task) +
// encode("\n"), truncated to max_length, right-padded with the pad id (0 when
// the model defines none) and a mask that is false on the padding.
// sentencepiece runs inside libguard_spm_shim.so, loaded on first use with
// RTLD_LOCAL | RTLD_DEEPBIND: Debian's libsentencepiece bundles a protobuf whose
// exported symbols crash next to libtorch's libprotobuf when linked directly.
// GUARD_SPM_SHIM (environment) overrides the shim's built path.
#pragma once

#include <cstdint>
#include <map>
#include <memory>
#include <string>
#include <vector>

namespace guard {
namespace pi0 {

// The token ids and mask of one instruction.
struct Pi0Tokens {
  std::vector<std::int64_t> ids;  // (max_length)
  std::vector<bool> mask;         // (max_length), true = real token
};

class Pi0Tokenizer {
 public:
  // Loads a sentencepiece model file; throws std::runtime_error naming it on failure.
  explicit Pi0Tokenizer(const std::string& model_file);
  ~Pi0Tokenizer();
  Pi0Tokenizer(Pi0Tokenizer&&) noexcept;
  Pi0Tokenizer& operator=(Pi0Tokenizer&&) noexcept;

  // The instruction's tokens, padded / truncated to max_length.
  Pi0Tokens encode(const std::string& task, std::int64_t max_length) const;
  // The sentencepiece pieces of plain text (no bos, no newline).
  std::vector<std::int64_t> encode_plain(const std::string& text) const;
  std::int64_t vocab_size() const;
  std::int64_t bos_id() const;
  std::int64_t pad_id() const;

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

// Trains a sentencepiece model with SentencePieceTrainer flags (key -> value,
// e.g. {"input", path}, {"model_prefix", p}, {"vocab_size", "60"}); for tests
// and small benchmarks. Throws std::runtime_error with the trainer's message.
void train_sentencepiece(const std::map<std::string, std::string>& flags);

}  // namespace pi0
}  // namespace guard
