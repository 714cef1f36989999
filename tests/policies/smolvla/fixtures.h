// Shared fixtures of the SmolVLA tests: tiny inputs with language padding.
#pragma once

#include <torch/torch.h>

#include "guard/core/flow_sampler.h"
#include "guard/policies/smolvla/policy.h"

namespace smolvla_test {

// Inputs for SmolVLAConfig::tiny(): B observations, `n_real` real tokens of L.
inline guard::smolvla::PrefixInputs tiny_inputs(const guard::smolvla::SmolVLAConfig& c, std::int64_t B,
                                                std::int64_t n_real, std::uint64_t seed) {
  guard::smolvla::PrefixInputs in;
  const auto S = c.prefix.vision.image_size;
  in.images = torch::tanh(guard::gaussian_noise({B, c.prefix.n_cameras, 3, S, S}, seed));
  const auto L = c.tokenizer_max_length;
  in.tokens = torch::zeros({B, L}, torch::kLong);
  in.token_mask = torch::zeros({B, L}, torch::kBool);
  for (std::int64_t b = 0; b < B; ++b)
    for (std::int64_t i = 0; i < n_real; ++i) {
      in.tokens[b][i] = (7 * i + 3 * b + 1) % c.prefix.text.vocab_size;
      in.token_mask[b][i] = true;
    }
  in.state = guard::gaussian_noise({B, c.prefix.max_state_dim}, seed + 1);
  return in;
}

}  // namespace smolvla_test
