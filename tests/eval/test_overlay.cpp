// The saliency overlay: token geometry (which image cell a visual position
// encodes), the ranking of language tokens, and the PNG; the overhead table.
#include <gtest/gtest.h>

#include <filesystem>

#include "guard/core/kv_cache.h"
#include "guard/eval/report.h"
#include "guard/eval/saliency_overlay.h"
#include "guard_test_config.h"

namespace fs = std::filesystem;

namespace {

// Two cameras of 4 x 4 tokens, 5 language slots (3 real, 2 padding), a state token; 3 chunk steps.
guard::eval::OverlayEpisode synthetic_episode() {
  guard::eval::OverlayEpisode e;
  auto& r = e.record;
  r.n_chunks = 3;
  r.image_size = 64;
  for (int i = 0; i < 32; ++i) r.kinds.push_back(static_cast<std::uint8_t>(guard::TokenKind::kVisual));
  for (int i = 0; i < 3; ++i) r.kinds.push_back(static_cast<std::uint8_t>(guard::TokenKind::kLanguage));
  for (int i = 0; i < 2; ++i) r.kinds.push_back(static_cast<std::uint8_t>(guard::TokenKind::kPadding));
  r.kinds.push_back(static_cast<std::uint8_t>(guard::TokenKind::kOther));
  r.n_positions = static_cast<int>(r.kinds.size());
  r.saliency.assign(static_cast<std::size_t>(r.n_chunks * r.n_positions), 0.01f);
  for (int t = 0; t < r.n_chunks; ++t) {
    float* g = &r.saliency[static_cast<std::size_t>(t * r.n_positions)];
    g[6] = 0.9f;        // camera 0, row 1, col 2
    g[16 + 13] = 0.5f;  // camera 1, row 3, col 1
    g[32 + 2] = 0.7f;   // language "cube"
    g[32] = 0.2f;       // "pick"
  }
  e.language_tokens = {"pick", "the", "cube"};
  e.frames.image_size = 64;
  for (int t = 0; t < r.n_chunks; ++t) {
    std::vector<std::uint8_t> a(64 * 64 * 3), w(64 * 64 * 3);
    for (std::size_t i = 0; i < a.size(); ++i) {
      a[i] = static_cast<std::uint8_t>((i * 7 + t) % 256);
      w[i] = static_cast<std::uint8_t>((i * 3) % 256);
    }
    e.frames.agentview.push_back(a);
    e.frames.eye_in_hand.push_back(w);
  }
  e.title = "failure: pick the cube";
  return e;
}

}  // namespace

TEST(SaliencyOverlay, VisualPositionsMapToTheirImageCells) {
  const auto e = synthetic_episode();
  const auto cells = guard::eval::top_visual_cells(e.record, 1, 2, 2);
  ASSERT_EQ(cells.size(), 2u);
  EXPECT_EQ(cells[0].camera, 0);
  EXPECT_EQ(cells[0].row, 1);
  EXPECT_EQ(cells[0].col, 2);
  EXPECT_EQ(cells[0].position, 6);
  EXPECT_EQ(cells[0].side, 4);
  EXPECT_FLOAT_EQ(cells[0].saliency, 0.9f);
  EXPECT_EQ(cells[1].camera, 1);
  EXPECT_EQ(cells[1].row, 3);
  EXPECT_EQ(cells[1].col, 1);
  EXPECT_EQ(guard::eval::top_language_tokens(e, 2, 2), (std::vector<std::string>{"cube", "pick"}));
  // 32 visual positions are not 3 cameras' square grids
  EXPECT_THROW(guard::eval::top_visual_cells(e.record, 0, 3, 1), std::invalid_argument);
  EXPECT_THROW(guard::eval::top_visual_cells(e.record, 3, 2, 1), std::out_of_range);
}

TEST(SaliencyOverlay, DrawsANonEmptyPng) {
  const auto dir = fs::path(GUARD_BINARY_DIR) / "test_overlay_out";
  fs::remove_all(dir);
  auto a = synthetic_episode(), b = synthetic_episode();
  b.title = "success: pick the cube";
  guard::eval::OverlayConfig cfg;
  cfg.checkpoints = 3;
  const auto png = guard::eval::render_saliency_overlay({a, b}, dir.string(), cfg);
  ASSERT_TRUE(fs::exists(png));
  EXPECT_GT(fs::file_size(png), 5000u);
  // frames that do not match the chunk steps are refused
  a.frames.agentview.pop_back();
  EXPECT_THROW(guard::eval::render_saliency_overlay({a}, dir.string(), cfg), std::invalid_argument);
}

TEST(Report, OverheadTableShowsStagesAndRatios) {
  const nlohmann::json flops = {{"vision_gflops", 1.5},       {"prefix_gflops", 2.0},     {"expert_step_gflops", 0.25},
                                {"n_steps", 10},             {"saliency_backward_gflops", 1.0}, {"probe_gflops", 0.5},
                                {"generation_tflops", 0.006}, {"with_guard_tflops", 0.0075}, {"flop_ratio", 1.25}};
  const nlohmann::json o = {
      {"policy", "shipped policy"},
      {"runs", {{{"saliency_steps", "all"}, {"plain_ms", 10.0}, {"guard_ms", 14.0}, {"ratio", 1.4}, {"flops", flops},
                 {"chunk_max_abs_diff", 0.0}}}},
      {"reference_flops", {{"SmolVLA", flops}}},
      {"reps", 5},
      {"blas", "openblas"},
      {"threads", 1}};
  const auto t = guard::eval::render_overhead(o);
  EXPECT_NE(t.find("| Expert step x K (GFLOPs) | 2.500 (K = 10) | 2.500 (K = 10) |"), std::string::npos) << t;
  EXPECT_NE(t.find("**1.25x**"), std::string::npos);
  EXPECT_NE(t.find("| **Wall-clock ratio** | **1.40x** | - |"), std::string::npos) << t;
  EXPECT_NE(t.find("10.0 / 14.0"), std::string::npos);
  EXPECT_NE(guard::eval::render_overhead({{"x", 1}}).find("```json"), std::string::npos);
}
