#include "guard/policies/pi0/tokenizer.h"

#include <dlfcn.h>

#include <cstdlib>
#include <mutex>
#include <stdexcept>
#include <string>
#include <vector>

#include "policies/pi0/spm_shim.h"

#ifndef GUARD_SPM_SHIM_PATH
#define GUARD_SPM_SHIM_PATH "libguard_spm_shim.so"
#endif
#ifndef GUARD_SPM_SHIM_INSTALLED
#define GUARD_SPM_SHIM_INSTALLED "libguard_spm_shim.so"
#endif

namespace guard {
namespace pi0 {

namespace {

// The shim's functions, loaded once: from GUARD_SPM_SHIM if set, else from the build tree,
// else from where `cmake --install` puts it, else by name (the loader's search path).
struct Shim {
  guard_spm_load_fn load = nullptr;
  guard_spm_free_fn free = nullptr;
  guard_spm_encode_fn encode = nullptr;
  guard_spm_id_fn bos = nullptr, pad = nullptr, size = nullptr;
  guard_spm_train_fn train = nullptr;
};

const Shim& shim() {
  static Shim s;
  static std::string error;
  static std::once_flag once;
  std::call_once(once, [] {
    const char* env = std::getenv("GUARD_SPM_SHIM");
    std::vector<std::string> candidates;
    if (env && *env) candidates = {env};
    else candidates = {GUARD_SPM_SHIM_PATH, GUARD_SPM_SHIM_INSTALLED, "libguard_spm_shim.so"};
    void* h = nullptr;
    std::string path, tried;
    for (const auto& c : candidates) {
      // RTLD_DEEPBIND: sentencepiece binds to its own protobuf copy, not libtorch's libprotobuf.
      h = dlopen(c.c_str(), RTLD_NOW | RTLD_LOCAL | RTLD_DEEPBIND);
      if (h) {
        path = c;
        break;
      }
      const char* e = dlerror();
      tried += (tried.empty() ? "" : "; ") + c + ": " + (e ? e : "unknown error");
    }
    if (!h) {
      error = "pi0 tokenizer: cannot load the sentencepiece shim (" + tried + "); set GUARD_SPM_SHIM to its path";
      return;
    }
    s.load = reinterpret_cast<guard_spm_load_fn>(dlsym(h, "guard_spm_load"));
    s.free = reinterpret_cast<guard_spm_free_fn>(dlsym(h, "guard_spm_free"));
    s.encode = reinterpret_cast<guard_spm_encode_fn>(dlsym(h, "guard_spm_encode"));
    s.bos = reinterpret_cast<guard_spm_id_fn>(dlsym(h, "guard_spm_bos"));
    s.pad = reinterpret_cast<guard_spm_id_fn>(dlsym(h, "guard_spm_pad"));
    s.size = reinterpret_cast<guard_spm_id_fn>(dlsym(h, "guard_spm_size"));
    s.train = reinterpret_cast<guard_spm_train_fn>(dlsym(h, "guard_spm_train"));
    if (!s.load || !s.free || !s.encode || !s.bos || !s.pad || !s.size || !s.train) {
      error = "pi0 tokenizer: " + path + " lacks the guard_spm_* functions";
      s = Shim{};
    }
  });
  if (!s.load) throw std::runtime_error(error);
  return s;
}

}  // namespace

struct Pi0Tokenizer::Impl {
  void* model = nullptr;
  std::string file;
  ~Impl() {
    if (model) shim().free(model);
  }
};

Pi0Tokenizer::Pi0Tokenizer(const std::string& model_file) : impl_(std::make_unique<Impl>()) {
  impl_->file = model_file;
  char err[512] = {0};
  impl_->model = shim().load(model_file.c_str(), err, sizeof(err));
  if (!impl_->model) throw std::runtime_error(model_file + ": not a sentencepiece model (" + err + ")");
}

Pi0Tokenizer::~Pi0Tokenizer() = default;
Pi0Tokenizer::Pi0Tokenizer(Pi0Tokenizer&&) noexcept = default;
Pi0Tokenizer& Pi0Tokenizer::operator=(Pi0Tokenizer&&) noexcept = default;

std::vector<std::int64_t> Pi0Tokenizer::encode_plain(const std::string& text) const {
  char err[512] = {0};
  std::vector<int> ids(text.size() + 8);
  int n = shim().encode(impl_->model, text.c_str(), ids.data(), static_cast<int>(ids.size()), err, sizeof(err));
  if (n > static_cast<int>(ids.size())) {
    ids.resize(static_cast<std::size_t>(n));
    n = shim().encode(impl_->model, text.c_str(), ids.data(), n, err, sizeof(err));
  }
  if (n < 0) throw std::runtime_error(impl_->file + ": cannot encode text (" + err + ")");
  return std::vector<std::int64_t>(ids.begin(), ids.begin() + n);
}

Pi0Tokens Pi0Tokenizer::encode(const std::string& task, std::int64_t max_length) const {
  if (max_length <= 0) throw std::invalid_argument("pi0 tokenizer: max_length must be > 0");
  std::vector<std::int64_t> ids;
  if (bos_id() >= 0) ids.push_back(bos_id());
  for (auto i : encode_plain(task)) ids.push_back(i);
  for (auto i : encode_plain("\n")) ids.push_back(i);
  Pi0Tokens out;
  out.ids.assign(static_cast<std::size_t>(max_length), pad_id());
  out.mask.assign(static_cast<std::size_t>(max_length), false);
  for (std::size_t i = 0; i < ids.size() && i < out.ids.size(); ++i) {
    out.ids[i] = ids[i];
    out.mask[i] = true;
  }
  return out;
}

std::int64_t Pi0Tokenizer::vocab_size() const { return shim().size(impl_->model); }
std::int64_t Pi0Tokenizer::bos_id() const { return shim().bos(impl_->model); }
std::int64_t Pi0Tokenizer::pad_id() const {
  const auto p = shim().pad(impl_->model);
  return p >= 0 ? p : 0;
}

void train_sentencepiece(const std::map<std::string, std::string>& flags) {
  std::vector<const char*> keys, values;
  for (const auto& kv : flags) {
    keys.push_back(kv.first.c_str());
    values.push_back(kv.second.c_str());
  }
  char err[512] = {0};
  if (shim().train(keys.data(), values.data(), static_cast<int>(keys.size()), err, sizeof(err)) != 0)
    throw std::runtime_error(std::string("sentencepiece training failed: ") + err);
}

}  // namespace pi0
}  // namespace guard
