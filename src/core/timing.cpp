#include "guard/core/timing.h"

#include <fstream>

namespace guard {

std::string active_blas() {
  std::ifstream maps("/proc/self/maps");
  std::string line, found = "unknown";
  while (std::getline(maps, line)) {
    if (line.find("openblas-openmp") != std::string::npos) return "openblas-openmp";
    if (line.find("openblas-pthread") != std::string::npos) return "openblas-pthread";
    if (line.find("openblas") != std::string::npos) found = "openblas";
    if (line.find("/blas/libblas.so") != std::string::npos && found == "unknown") found = "reference";
    if (line.find("blis") != std::string::npos && found == "unknown") found = "blis";
  }
  return found;
}

}  // namespace guard
