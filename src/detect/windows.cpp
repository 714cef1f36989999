// Uniform window sampling.
#include "guard/detect/windows.h"

#include <cmath>
#include <stdexcept>

namespace guard {

std::vector<std::string> WindowConfig::problems() const {
  std::vector<std::string> out;
  if (length < 1) out.push_back("window: length w must be >= 1, got " + std::to_string(length));
  if (per_episode < 1) out.push_back("window: per_episode n must be >= 1, got " + std::to_string(per_episode));
  return out;
}

std::vector<std::size_t> uniform_window_starts(std::size_t T, std::size_t w, std::size_t n) {
  if (w == 0 || n == 0) throw std::invalid_argument("uniform_window_starts: w and n must be >= 1");
  if (T < w)
    throw std::invalid_argument("uniform_window_starts: episode of " + std::to_string(T) +
                                " steps is shorter than the window w=" + std::to_string(w));
  const std::size_t span = T - w;
  std::vector<std::size_t> out(n);
  if (n == 1) {
    out[0] = span / 2;
    return out;
  }
  for (std::size_t k = 0; k < n; ++k)
    out[k] = static_cast<std::size_t>(std::llround(static_cast<double>(k) * static_cast<double>(span) /
                                                   static_cast<double>(n - 1)));
  return out;
}

std::vector<WindowRef> sample_windows(const std::vector<std::size_t>& lengths, const WindowConfig& cfg,
                                      std::size_t* n_short) {
  const auto p = cfg.problems();
  if (!p.empty()) throw std::invalid_argument(p.front());
  const std::size_t w = static_cast<std::size_t>(cfg.length);
  const std::size_t n = static_cast<std::size_t>(cfg.per_episode);
  std::vector<WindowRef> out;
  std::size_t shorts = 0;
  for (std::size_t e = 0; e < lengths.size(); ++e) {
    const std::size_t T = lengths[e];
    if (T == 0) continue;
    if (T < w) {
      ++shorts;
      if (cfg.short_episodes == ShortEpisodeRule::kWholeEpisode) out.push_back({e, 0, T});
      continue;
    }
    for (std::size_t s : uniform_window_starts(T, w, n)) out.push_back({e, s, w});
  }
  if (n_short) *n_short = shorts;
  return out;
}

ShortEpisodeRule parse_short_episode_rule(const std::string& name) {
  if (name == "whole_episode") return ShortEpisodeRule::kWholeEpisode;
  if (name == "skip") return ShortEpisodeRule::kSkip;
  throw std::invalid_argument("short_episodes rule: expected whole_episode or skip, got '" + name + "'");
}

std::string to_string(ShortEpisodeRule rule) {
  return rule == ShortEpisodeRule::kWholeEpisode ? "whole_episode" : "skip";
}

}  // namespace guard
