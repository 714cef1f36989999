// Training windows (w, n): n windows of w steps spaced uniformly through each
// episode (paper eq. for X_{s:s+L-1}; appendix "Hyperparameter Search" (w,n)).
#pragma once

#include <cstddef>
#include <string>
#include <vector>

namespace guard {

// What to do with an episode shorter than the window length w.
enum class ShortEpisodeRule {
  kWholeEpisode,  // one window covering the whole episode (length T < w, right-padded and masked)
  kSkip,          // no window from that episode (counted)
};

// A temporal-window configuration (w, n).
struct WindowConfig {
  int length = 20;        // w: steps per window (= classifier window L)
  int per_episode = 8;    // n: windows sampled per episode
  ShortEpisodeRule short_episodes = ShortEpisodeRule::kWholeEpisode;  // episodes with T < w

  // Every problem (w >= 1, n >= 1).
  std::vector<std::string> problems() const;
};

// A sampled window: episode index, first step, number of valid steps (<= w).
struct WindowRef {
  std::size_t episode = 0;  // index into the episode list it was sampled from
  std::size_t start = 0;    // s: first step
  std::size_t length = 0;   // valid steps: w, or T for a short episode
};

// Start steps of n windows of length w in an episode of T >= w steps: s_k =
// round(k (T - w) / (n - 1)), k = 0..n-1 (n = 1: the centred window); duplicates
// are kept when T - w < n - 1, so every episode contributes n windows.
std::vector<std::size_t> uniform_window_starts(std::size_t T, std::size_t w, std::size_t n);

// Windows of every episode with the given lengths, following cfg (episodes of
// length 0 are skipped). `n_short` receives the number of episodes shorter than w.
std::vector<WindowRef> sample_windows(const std::vector<std::size_t>& lengths, const WindowConfig& cfg,
                                      std::size_t* n_short = nullptr);

// Parses "whole_episode" | "skip".
ShortEpisodeRule parse_short_episode_rule(const std::string& name);
// The name accepted by parse_short_episode_rule.
std::string to_string(ShortEpisodeRule rule);

}  // namespace guard
