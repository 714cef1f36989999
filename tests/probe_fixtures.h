// Shared fixtures of the core and probe tests: random KV caches with a
// SmolVLA-like layout [visual | language | state | padding].
#pragma once

#include <ATen/CPUGeneratorImpl.h>
#include <torch/torch.h>

#include <vector>

#include "guard/core/kv_cache.h"

namespace guard::testing {

struct CacheLayout {
  int n_layers = 2;
  int n_heads = 2;
  int head_dim = 5;
  int n_visual = 12;
  int n_language = 6;
  int n_state = 1;
  int n_padding = 2;
  at::ScalarType dtype = at::kFloat;
};

inline KVCache random_cache(const CacheLayout& c, std::uint64_t seed) {
  auto gen = at::detail::createCPUGenerator(seed);
  KVCache cache;
  for (int i = 0; i < c.n_visual; ++i) cache.kinds.push_back(TokenKind::kVisual);
  for (int i = 0; i < c.n_language; ++i) cache.kinds.push_back(TokenKind::kLanguage);
  for (int i = 0; i < c.n_state; ++i) cache.kinds.push_back(TokenKind::kOther);
  for (int i = 0; i < c.n_padding; ++i) cache.kinds.push_back(TokenKind::kPadding);
  const auto N = static_cast<std::int64_t>(cache.kinds.size());
  for (int l = 0; l < c.n_layers; ++l) {
    cache.keys.push_back(torch::randn({1, c.n_heads, N, c.head_dim}, gen).to(c.dtype));
    cache.values.push_back(torch::randn({1, c.n_heads, N, c.head_dim}, gen).to(c.dtype));
  }
  return cache;
}

}  // namespace guard::testing
