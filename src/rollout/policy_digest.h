// Internal: the FNV-1a digest behind the loop policies' identity() (the
// policy field of a rollout file's fingerprint): parameters by name, shape and
// float32 bytes, then the normaliser's statistics, in a fixed order.
#pragma once

#include <ATen/core/Tensor.h>
#include <torch/torch.h>

#include <cstdint>
#include <cstdio>
#include <string>
#include <utility>
#include <vector>

#include "guard/policies/smolvla/normalizer.h"

namespace guard::rollout::digest {

struct Fnv64 {
  std::uint64_t h = 1469598103934665603ull;
  void bytes(const void* p, std::size_t n) {
    const auto* b = static_cast<const unsigned char*>(p);
    for (std::size_t i = 0; i < n; ++i) h = (h ^ b[i]) * 1099511628211ull;
  }
  void text(const std::string& s) {
    bytes(s.data(), s.size());
    bytes("\0", 1);
  }
  template <class T>
  void value(T v) { bytes(&v, sizeof v); }
  // "<prefix>-<16 hex digits>".
  std::string tag(const std::string& prefix) const {
    char hex[17];
    std::snprintf(hex, sizeof hex, "%016llx", static_cast<unsigned long long>(h));
    return prefix + "-" + hex;
  }
};

// Every parameter: name, shape, float32 bytes.
inline void parameters(Fnv64& f, const std::vector<std::pair<std::string, at::Tensor>>& named) {
  torch::NoGradGuard ng;
  for (const auto& [name, p] : named) {
    f.text(name);
    for (auto d : p.sizes()) f.value<std::int64_t>(d);
    const at::Tensor c = p.detach().to(torch::kFloat32).contiguous().cpu();
    f.bytes(c.data_ptr(), static_cast<std::size_t>(c.numel()) * sizeof(float));
  }
}

// The normaliser: per feature its mode and statistics, then eps.
inline void normalizer(Fnv64& f, const smolvla::Normalizer& norm) {
  for (const auto& [feature, st] : norm.features) {
    f.text(feature);
    f.text(smolvla::norm_mode_name(st.mode));
    for (const auto& [stat, v] : st.stats) {
      f.text(stat);
      f.bytes(v.data(), v.size() * sizeof(float));
    }
  }
  f.value<double>(norm.eps);
}

}  // namespace guard::rollout::digest
