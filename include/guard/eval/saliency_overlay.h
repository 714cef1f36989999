// The saliency overlay figure (paper figure "where the policy looks"): for a
// few episodes, the frames of both cameras at evenly spaced progress
// checkpoints, the most salient visual tokens of that chunk step boxed on the
// image region they encode, and the most salient language tokens listed.
// Token geometry: the visual positions of the cache are the cameras' token
// grids in camera order, each a row-major g x g grid (g = sqrt(tokens per
// camera)) of square cells of image_size / g pixels (SmolVLA: patches merged
// by the pixel shuffle).
#pragma once

#include <string>
#include <vector>

#include "guard/rollout/episode_record.h"
#include "guard/rollout/runner.h"

namespace guard::eval {

struct OverlayEpisode {
  std::string title;                         // e.g. "failure: put the red cube in the bowl"
  rollout::EpisodeRecord record;             // saliency, kinds, n_chunks, image size
  rollout::EpisodeFrames frames;             // per chunk step (recorded or rollout::replay_frames)
  std::vector<std::string> language_tokens;  // one per kLanguage position, in position order
};

struct OverlayConfig {
  int checkpoints = 5;    // frames per episode, chunk steps spread over the episode
  int top_visual = 4;     // boxed tokens per frame pair (over both cameras)
  int top_language = 3;   // listed tokens per checkpoint
};

// The boxed cells of one chunk step: (camera, row, col) of the top_visual
// most salient visual positions, most salient first. Throws when the visual
// positions do not form n_cameras equal square grids.
struct TokenCell {
  int camera = 0, row = 0, col = 0, position = 0;
  int side = 0;  // cells per grid row of its camera
  float saliency = 0;
};
std::vector<TokenCell> top_visual_cells(const rollout::EpisodeRecord& record, int chunk_step, int n_cameras, int top);
// The top most salient language tokens of a chunk step (strings), most salient first.
std::vector<std::string> top_language_tokens(const OverlayEpisode& episode, int chunk_step, int top);

// Writes DIR/saliency_overlay.png (+ .gp and the frame .rgb files); returns its path.
std::string render_saliency_overlay(const std::vector<OverlayEpisode>& episodes, const std::string& dir,
                                    const OverlayConfig& config = {});

}  // namespace guard::eval
