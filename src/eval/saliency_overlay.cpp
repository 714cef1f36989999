#include "guard/eval/saliency_overlay.h"

#include <algorithm>
#include <cmath>
#include <filesystem>
#include <fstream>
#include <numeric>
#include <sstream>
#include <stdexcept>

#include "eval/gnuplot.h"

namespace guard::eval {

namespace {

namespace fs = std::filesystem;

const float* step_saliency(const rollout::EpisodeRecord& r, int t) {
  if (t < 0 || t >= r.n_chunks) throw std::out_of_range("saliency overlay: chunk step " + std::to_string(t) + " outside the episode");
  if (r.saliency.size() != static_cast<std::size_t>(r.n_chunks) * r.n_positions)
    throw std::invalid_argument("saliency overlay: episode " + std::to_string(r.global_index) + " has " +
                                std::to_string(r.saliency.size()) + " saliency values, expected n_chunks x N");
  return r.saliency.data() + static_cast<std::size_t>(t) * r.n_positions;
}

std::string escape(const std::string& s) {
  std::string out;
  for (char c : s) {
    if (c == '\n') { out += "\\\\n"; continue; }
    if (c == '"' || c == '\\') out += '\\';
    if (c == '_' || c == '^' || c == '{' || c == '}' || c == '@' || c == '&' || c == '~') out += "\\\\";
    out += c;
  }
  return out;
}

}  // namespace

std::vector<TokenCell> top_visual_cells(const rollout::EpisodeRecord& r, int t, int n_cameras, int top) {
  const float* g = step_saliency(r, t);
  std::vector<int> vis;
  for (int i = 0; i < r.n_positions; ++i)
    if (static_cast<TokenKind>(r.kinds[static_cast<std::size_t>(i)]) == TokenKind::kVisual) vis.push_back(i);
  if (n_cameras < 1 || vis.empty() || vis.size() % static_cast<std::size_t>(n_cameras) != 0)
    throw std::invalid_argument("saliency overlay: " + std::to_string(vis.size()) + " visual positions do not split into " +
                                std::to_string(n_cameras) + " cameras");
  const int per_camera = static_cast<int>(vis.size()) / n_cameras;
  const int side = static_cast<int>(std::lround(std::sqrt(static_cast<double>(per_camera))));
  if (side * side != per_camera)
    throw std::invalid_argument("saliency overlay: " + std::to_string(per_camera) + " tokens per camera are not a square grid");
  std::vector<int> order(vis.size());
  std::iota(order.begin(), order.end(), 0);
  std::stable_sort(order.begin(), order.end(), [&](int a, int b) { return g[vis[a]] > g[vis[b]]; });
  std::vector<TokenCell> out;
  for (int k = 0; k < std::min<int>(top, static_cast<int>(order.size())); ++k) {
    const int j = order[static_cast<std::size_t>(k)];
    TokenCell c;
    c.camera = j / per_camera;
    c.row = (j % per_camera) / side;
    c.col = (j % per_camera) % side;
    c.position = vis[static_cast<std::size_t>(j)];
    c.side = side;
    c.saliency = g[c.position];
    out.push_back(c);
  }
  return out;
}

std::vector<std::string> top_language_tokens(const OverlayEpisode& e, int t, int top) {
  const float* g = step_saliency(e.record, t);
  std::vector<int> lang;
  for (int i = 0; i < e.record.n_positions; ++i)
    if (static_cast<TokenKind>(e.record.kinds[static_cast<std::size_t>(i)]) == TokenKind::kLanguage) lang.push_back(i);
  std::vector<int> order(lang.size());
  std::iota(order.begin(), order.end(), 0);
  std::stable_sort(order.begin(), order.end(), [&](int a, int b) { return g[lang[a]] > g[lang[b]]; });
  std::vector<std::string> out;
  for (int k = 0; k < std::min<int>(top, static_cast<int>(order.size())); ++k) {
    const auto j = static_cast<std::size_t>(order[static_cast<std::size_t>(k)]);
    out.push_back(j < e.language_tokens.size() ? e.language_tokens[j] : "#" + std::to_string(lang[j]));
  }
  return out;
}

std::string render_saliency_overlay(const std::vector<OverlayEpisode>& episodes, const std::string& dir,
                                    const OverlayConfig& cfg) {
  if (episodes.empty()) throw std::invalid_argument("saliency overlay: no episodes");
  fs::create_directories(dir);
  const int cols = cfg.checkpoints;
  const double top_margin = 0.05;
  const double block_h = (1.0 - top_margin) / episodes.size();
  const double cell_w = 1.0 / cols;
  std::ostringstream gp;
  gp << "set multiplot\nunset key\nunset tics\nunset border\nunset colorbox\nset size ratio -1\n";
  // labels are drawn with the next plot, then removed, so each is drawn once
  std::string pending = "set label 1 'Boxes: most salient visual tokens (yellow = rank 1); blue: most salient language "
                        "tokens' at screen 0.01,0.985 font 'Sans,12'\n";
  int file_no = 0;
  for (std::size_t e = 0; e < episodes.size(); ++e) {
    const auto& ep = episodes[e];
    const int S = ep.frames.image_size;
    if (static_cast<int>(ep.frames.agentview.size()) != ep.record.n_chunks)
      throw std::invalid_argument("saliency overlay: episode " + std::to_string(ep.record.global_index) + " has " +
                                  std::to_string(ep.frames.agentview.size()) + " frames for " +
                                  std::to_string(ep.record.n_chunks) + " chunk steps");
    const double y0 = 1.0 - top_margin - (e + 1) * block_h;  // bottom of this block
    {
      std::ostringstream l;
      l << "set label 2 \"" << escape(ep.title) << "\" at screen 0.01," << y0 + block_h - 0.012 << " font 'Sans,11'\n";
      pending += l.str();
    }
    for (int c = 0; c < cols; ++c) {
      const int t = cols == 1 ? 0 : static_cast<int>(std::lround(static_cast<double>(c) * (ep.record.n_chunks - 1) / (cols - 1)));
      const auto cells = top_visual_cells(ep.record, t, 2, cfg.top_visual);
      const auto words = top_language_tokens(ep, t, cfg.top_language);
      for (int cam = 0; cam < 2; ++cam) {
        const auto& img = cam == 0 ? ep.frames.agentview[static_cast<std::size_t>(t)] : ep.frames.eye_in_hand[static_cast<std::size_t>(t)];
        const std::string file = "overlay_" + std::to_string(file_no++) + ".rgb";
        std::ofstream(fs::path(detail::figure_data_dir(dir)) / file, std::ios::binary).write(reinterpret_cast<const char*>(img.data()),
                                                                    static_cast<std::streamsize>(img.size()));
        const double h = (block_h - 0.045) / 2;
        const double oy = y0 + 0.04 + (1 - cam) * h;
        gp << "set origin " << c * cell_w << "," << oy << "\nset size " << cell_w << "," << h << "\n";
        gp << "set xrange [-0.5:" << S - 0.5 << "]\nset yrange [-0.5:" << S - 0.5 << "]\n";
        gp << "unset object\n";
        int obj = 1;
        for (std::size_t k = 0; k < cells.size(); ++k) {
          if (cells[k].camera != cam) continue;
          const double px = static_cast<double>(S) / cells[k].side;
          const double xa = cells[k].col * px - 0.5, xb = (cells[k].col + 1) * px - 0.5;
          const double ya = S - 0.5 - (cells[k].row + 1) * px, yb = S - 0.5 - cells[k].row * px;
          gp << "set object " << obj++ << " rect from " << xa << "," << ya << " to " << xb << "," << yb
             << " front fillstyle empty border lc rgb '" << (k == 0 ? "#ffff00" : "#ff8c00") << "' lw "
             << (k == 0 ? 3 : 2) << "\n";
        }
        std::string tl = (cam == 0 ? "front, " : "wrist, ") + std::string("step ") + std::to_string(t);
        gp << "set title \"" << escape(tl) << "\" offset 0,-0.6 font 'Sans,9'\n";
        if (cam == 1) {
          std::string list = "language: ";
          for (const auto& w : words) list += (list == "language: " ? "" : ", ") + w;
          std::ostringstream l;
          l << "set label 3 \"" << escape(list) << "\" at screen " << c * cell_w + 0.01 << "," << y0 + 0.02
            << " font 'Sans,10' tc rgb '#1f4e9a'\n";
          pending += l.str();
        }
        gp << pending;
        gp << "plot '" << file << "' binary array=(" << S << "," << S << ") format='%uchar' flipy with rgbimage\n";
        if (!pending.empty()) gp << "unset label\n";
        pending.clear();
      }
    }
  }
  gp << "unset multiplot\n";
  return detail::run_gnuplot(dir, "saliency_overlay", gp.str(), 1100, 400 * static_cast<int>(episodes.size()) + 40);
}

}  // namespace guard::eval
