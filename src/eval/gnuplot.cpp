#include "eval/gnuplot.h"

#include <cstdio>
#include <filesystem>
#include <fstream>
#include <stdexcept>

namespace guard::eval::detail {

std::string run_gnuplot(const std::string& dir, const std::string& name, const std::string& script, int width,
                        int height) {
  namespace fs = std::filesystem;
  const std::string gp = (fs::path(dir) / (name + ".gp")).string();
  const std::string png = (fs::path(dir) / (name + ".png")).string();
  {
    std::ofstream f(gp);
    f << "set terminal pngcairo size " << width << "," << height << " font 'Sans,11'\nset output '" << name
      << ".png'\n"
      << script;
  }
  const std::string cmd = "cd '" + dir + "' && gnuplot '" + name + ".gp' 2>&1";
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
