// Shared fixtures of the Pi0 tests: tiny inputs with language padding, temp dirs.
#pragma once

#include <torch/torch.h>

#include <filesystem>
#include <string>

#include "guard/core/flow_sampler.h"
#include "guard/policies/pi0/policy.h"
#include "guard_test_config.h"

namespace pi0_test {

// Inputs for a config: B observations, n_real real tokens of L (the rest padding).
inline guard::pi0::Pi0Inputs inputs(const guard::pi0::Pi0Config& c, std::int64_t B, std::int64_t n_real,
                                    std::uint64_t seed) {
  guard::pi0::Pi0Inputs in;
  const auto S = c.vision.image_size;
  in.images = torch::tanh(guard::gaussian_noise({B, c.n_cameras, 3, S, S}, seed));
  const auto L = c.tokenizer_max_length;
  in.tokens = torch::zeros({B, L}, torch::kLong);
  in.token_mask = torch::zeros({B, L}, torch::kBool);
  for (std::int64_t b = 0; b < B; ++b)
    for (std::int64_t i = 0; i < n_real; ++i) {
      in.tokens[b][i] = (7 * i + 3 * b + 1) % c.vocab_size;
      in.token_mask[b][i] = true;
    }
  return in;
}

// A fresh folder under the build tree (two build trees never share it).
inline std::string tmp_dir(const std::string& name) {
  const auto d = std::filesystem::path(GUARD_BINARY_DIR) / "test_tmp" / ("pi0_" + name);
  std::filesystem::remove_all(d);
  std::filesystem::create_directories(d);
  return d.string();
}

inline double max_abs_diff(const at::Tensor& a, const at::Tensor& b) {
  return (a.to(torch::kDouble) - b.to(torch::kDouble)).abs().max().item<double>();
}

}  // namespace pi0_test
