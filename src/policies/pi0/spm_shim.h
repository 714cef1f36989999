// Internal: the C interface of libguard_spm_shim.so, the one place that links
// Debian's libsentencepiece (its bundled protobuf must not meet libtorch's;
// pi0/tokenizer.cpp loads the shim with RTLD_LOCAL | RTLD_DEEPBIND). Every
// function reports failure through `err` (a NUL-terminated message of at most
// errlen bytes) and a null / negative return.
#pragma once

extern "C" {
// A loaded model, or null.
typedef void* (*guard_spm_load_fn)(const char* path, char* err, int errlen);
typedef void (*guard_spm_free_fn)(void* model);
// Encodes text into ids[0..cap); returns the number of ids (may exceed cap: call
// again with a larger buffer), or -1.
typedef int (*guard_spm_encode_fn)(void* model, const char* text, int* ids, int cap, char* err, int errlen);
// bos id, pad id (-1 when undefined), number of pieces.
typedef int (*guard_spm_id_fn)(void* model);
// Trains a model from n key/value flags (SentencePieceTrainer); 0 on success, -1 on failure.
typedef int (*guard_spm_train_fn)(const char* const* keys, const char* const* values, int n, char* err, int errlen);
}
