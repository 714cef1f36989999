#include "guard/core/kv_cache.h"

#include <torch/torch.h>

#include <sstream>
#include <stdexcept>

namespace guard {

const char* token_kind_name(TokenKind kind) {
  switch (kind) {
    case TokenKind::kVisual: return "visual";
    case TokenKind::kLanguage: return "language";
    case TokenKind::kOther: return "other";
    case TokenKind::kPadding: return "padding";
  }
  return "unknown";
}

namespace {

std::string shape_string(const at::Tensor& t) {
  std::ostringstream os;
  os << t.sizes();
  return os.str();
}

}  // namespace

std::int64_t KVCache::batch() const { return keys.empty() ? 0 : keys[0].size(0); }
std::int64_t KVCache::n_kv_heads() const { return keys.empty() ? 0 : keys[0].size(1); }
std::int64_t KVCache::head_dim() const { return keys.empty() ? 0 : keys[0].size(3); }

std::vector<std::string> KVCache::problems(bool check_finite) const {
  std::vector<std::string> out;
  if (keys.empty()) out.push_back("kv cache: no layers (keys is empty)");
  if (keys.size() != values.size()) {
    std::ostringstream os;
    os << "kv cache: " << keys.size() << " key layers but " << values.size() << " value layers";
    out.push_back(os.str());
  }
  if (!out.empty()) return out;
  const auto& ref = keys[0];
  for (std::size_t l = 0; l < keys.size(); ++l) {
    for (int kv = 0; kv < 2; ++kv) {
      const at::Tensor& t = kv == 0 ? keys[l] : values[l];
      const char* what = kv == 0 ? "keys" : "values";
      std::ostringstream os;
      os << "kv cache: " << what << "[" << l << "] ";
      if (!t.defined()) {
        out.push_back(os.str() + "is undefined");
        continue;
      }
      if (t.dim() != 4) {
        out.push_back(os.str() + "has shape " + shape_string(t) + ", expected [B, H_kv, N, D]");
        continue;
      }
      if (t.scalar_type() != at::kFloat) out.push_back(os.str() + "has dtype " + std::string(c10::toString(t.scalar_type())) + ", expected float32");
      if (ref.dim() == 4 && (t.size(0) != ref.size(0) || t.size(1) != ref.size(1) || t.size(3) != ref.size(3))) {
        out.push_back(os.str() + "has shape " + shape_string(t) + ", expected [B, H_kv, *, D] = " + shape_string(ref) + " like keys[0]");
      }
      if (t.size(2) != n_positions()) {
        std::ostringstream m;
        m << "has " << t.size(2) << " positions but " << n_positions() << " position labels were given";
        out.push_back(os.str() + m.str());
      }
      if (check_finite && t.dim() == 4 && !torch::isfinite(t).all().item<bool>()) {
        const auto n_bad = (~torch::isfinite(t)).sum().item<std::int64_t>();
        std::ostringstream m;
        m << "contains " << n_bad << " non-finite (NaN or Inf) entries";
        out.push_back(os.str() + m.str());
      }
    }
  }
  for (std::size_t i = 0; i < kinds.size(); ++i) {
    const int k = static_cast<int>(kinds[i]);
    if (k < 0 || k > 3) {
      std::ostringstream os;
      os << "kv cache: kinds[" << i << "] = " << k << ", expected 0 (visual), 1 (language), 2 (other) or 3 (padding)";
      out.push_back(os.str());
    }
  }
  return out;
}

void KVCache::validate(bool check_finite) const {
  const auto p = problems(check_finite);
  if (!p.empty()) throw std::invalid_argument(p.front());
}

bool KVCache::all_finite() const {
  for (std::size_t l = 0; l < keys.size(); ++l) {
    if (!torch::isfinite(keys[l]).all().item<bool>()) return false;
    if (!torch::isfinite(values[l]).all().item<bool>()) return false;
  }
  return true;
}

std::vector<std::int64_t> KVCache::positions(TokenKind kind) const {
  std::vector<std::int64_t> out;
  for (std::size_t i = 0; i < kinds.size(); ++i)
    if (kinds[i] == kind) out.push_back(static_cast<std::int64_t>(i));
  return out;
}

at::Tensor KVCache::attend_mask() const {
  auto mask = torch::empty({n_positions()}, torch::kBool);
  auto* m = mask.data_ptr<bool>();
  for (std::size_t i = 0; i < kinds.size(); ++i) m[i] = kinds[i] != TokenKind::kPadding;
  return mask;
}

namespace {

template <typename F>
KVCache map_cache(const KVCache& c, F f) {
  KVCache out;
  out.kinds = c.kinds;
  out.keys.reserve(c.keys.size());
  out.values.reserve(c.values.size());
  for (const auto& k : c.keys) out.keys.push_back(f(k));
  for (const auto& v : c.values) out.values.push_back(f(v));
  return out;
}

}  // namespace

KVCache KVCache::clone() const {
  return map_cache(*this, [](const at::Tensor& t) { return t.clone(); });
}

KVCache KVCache::detached_leaves() const {
  return map_cache(*this, [](const at::Tensor& t) { return t.detach().clone().requires_grad_(true); });
}

KVCache KVCache::repeat_batch(std::int64_t n) const {
  if (batch() != 1) {
    std::ostringstream os;
    os << "kv cache: repeat_batch needs batch 1, the cache has batch " << batch();
    throw std::invalid_argument(os.str());
  }
  return map_cache(*this, [n](const at::Tensor& t) { return t.expand({n, -1, -1, -1}).contiguous(); });
}

KVCache KVCache::tile_batch(std::int64_t n) const {
  if (n < 1) {
    std::ostringstream os;
    os << "kv cache: tile_batch needs n >= 1, got " << n;
    throw std::invalid_argument(os.str());
  }
  if (n == 1) return *this;
  return map_cache(*this, [n](const at::Tensor& t) { return t.repeat({n, 1, 1, 1}); });
}

KVCache KVCache::select_batch(std::int64_t b) const {
  return map_cache(*this, [b](const at::Tensor& t) { return t.narrow(0, b, 1); });
}

}  // namespace guard
