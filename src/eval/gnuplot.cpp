#include "eval/gnuplot.h"

#include <cstdio>
#include <filesystem>
#include <fstream>
#include <stdexcept>

namespace guard::eval::detail {

std::string figure_data_dir(const std::string& figures_dir) {
  namespace fs = std::filesystem;
  fs::path d = fs::path(figures_dir);
  if (d.filename().empty()) d = d.parent_path();  // a trailing slash
  const fs::path data = d.parent_path() / (d.filename().string() + "_data");
  fs::create_directories(data);
  return data.string();
}

std::string run_gnuplot(const std::string& figures_dir, const std::string& name, const std::string& script, int width,
                        int height) {
  namespace fs = std::filesystem;
  fs::create_directories(figures_dir);
  const std::string data = figure_data_dir(figures_dir);
  const std::string gp = (fs::path(data) / (name + ".gp")).string();
  const std::string png = fs::absolute(fs::path(figures_dir) / (name + ".png")).string();
  {
    std::ofstream f(gp);
    f << "set encoding utf8\nset terminal pngcairo size " << width << "," << height << " font 'Sans,11'\nset output '" << png
      << "'\n"
      << script;
    if (!f) throw std::runtime_error("figure " + name + ": cannot write " + gp);
  }
  const std::string cmd = "cd '" + data + "' && gnuplot '" + name + ".gp' 2>&1";
  FILE* p = popen(cmd.c_str(), "r");
  if (!p) throw std::runtime_error("figure " + name + ": cannot run gnuplot");
  std::string out;
  char buf[256];
  while (fgets(buf, sizeof buf, p)) out += buf;
  const int rc = pclose(p);
  if (rc != 0 || !fs::exists(png) || fs::file_size(png) == 0)
    throw std::runtime_error("figure " + name + ": gnuplot failed (is gnuplot-nox installed?): " + out);
  return png;
}

}  // namespace guard::eval::detail
