// libguard_spm_shim.so: sentencepiece behind a C interface (spm_shim.h).
#include "policies/pi0/spm_shim.h"

#include <sentencepiece_processor.h>
#include <sentencepiece_trainer.h>

#include <cstring>
#include <string>
#include <unordered_map>
#include <vector>

namespace {
void set_err(char* err, int errlen, const std::string& msg) {
  if (!err || errlen <= 0) return;
  std::strncpy(err, msg.c_str(), static_cast<std::size_t>(errlen - 1));
  err[errlen - 1] = '\0';
}
}  // namespace

extern "C" {

__attribute__((visibility("default"))) void* guard_spm_load(const char* path, char* err, int errlen) {
  auto* sp = new sentencepiece::SentencePieceProcessor();
  const auto status = sp->Load(path);
  if (!status.ok()) {
    set_err(err, errlen, status.ToString());
    delete sp;
    return nullptr;
  }
  return sp;
}

__attribute__((visibility("default"))) void guard_spm_free(void* model) {
  delete static_cast<sentencepiece::SentencePieceProcessor*>(model);
}

__attribute__((visibility("default"))) int guard_spm_encode(void* model, const char* text, int* ids, int cap, char* err,
                                                            int errlen) {
  std::vector<int> out;
  const auto status = static_cast<sentencepiece::SentencePieceProcessor*>(model)->Encode(text, &out);
  if (!status.ok()) {
    set_err(err, errlen, status.ToString());
    return -1;
  }
  for (std::size_t i = 0; i < out.size() && static_cast<int>(i) < cap; ++i) ids[i] = out[i];
  return static_cast<int>(out.size());
}

__attribute__((visibility("default"))) int guard_spm_bos(void* model) {
  return static_cast<sentencepiece::SentencePieceProcessor*>(model)->bos_id();
}
__attribute__((visibility("default"))) int guard_spm_pad(void* model) {
  return static_cast<sentencepiece::SentencePieceProcessor*>(model)->pad_id();
}
__attribute__((visibility("default"))) int guard_spm_size(void* model) {
  return static_cast<sentencepiece::SentencePieceProcessor*>(model)->GetPieceSize();
}

__attribute__((visibility("default"))) int guard_spm_train(const char* const* keys, const char* const* values, int n,
                                                           char* err, int errlen) {
  std::unordered_map<std::string, std::string> args;
  for (int i = 0; i < n; ++i) args[keys[i]] = values[i];
  const auto status = sentencepiece::SentencePieceTrainer::Train(args);
  if (!status.ok()) {
    set_err(err, errlen, status.ToString());
    return -1;
  }
  return 0;
}

}  // extern "C"
