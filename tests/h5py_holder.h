// A second process holding an HDF5 file open for reading (h5py, as a notebook would) until
// released: for the writers' wait-and-retry tests. Needs GUARD_SYSTEM_PYTHON (guard_test_config.h).
#pragma once

#include <gtest/gtest.h>

#include <chrono>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <string>
#include <thread>

namespace guard::testing {

// An h5py process holding a file open for reading, as a notebook would, until released.
class H5pyHolder {
 public:
  explicit H5pyHolder(const std::string& file) : held_(file + ".held"), release_(file + ".release") {
    const std::string script = file + ".hold.py";
    std::ofstream(script) << "import sys, os, time, h5py\n"
                             "f = h5py.File(sys.argv[1], 'r')\n"
                             "open(sys.argv[2], 'w').close()\n"
                             "for _ in range(1200):\n"
                             "    if os.path.exists(sys.argv[3]): break\n"
                             "    time.sleep(0.05)\n"
                             "f.close()\n"
                             "os.remove(sys.argv[2])\n";
    std::filesystem::remove(release_);
    const std::string cmd = std::string(GUARD_SYSTEM_PYTHON) + " " + script + " " + file + " " + held_ + " " + release_ + " &";
    EXPECT_EQ(std::system(cmd.c_str()), 0);
    for (int i = 0; i < 600 && !std::filesystem::exists(held_); ++i) std::this_thread::sleep_for(std::chrono::milliseconds(50));
    EXPECT_TRUE(std::filesystem::exists(held_)) << "the h5py holder did not start";
  }
  void release() {
    if (released_) return;
    released_ = true;
    std::ofstream(release_) << "";
    for (int i = 0; i < 600 && std::filesystem::exists(held_); ++i) std::this_thread::sleep_for(std::chrono::milliseconds(50));
    EXPECT_FALSE(std::filesystem::exists(held_)) << "the h5py holder did not let go";
  }
  ~H5pyHolder() { release(); }

 private:
  std::string held_, release_;
  bool released_ = false;
};

inline bool have_h5py() { return std::system(GUARD_SYSTEM_PYTHON " -c 'import h5py' 2>/dev/null") == 0; }

}  // namespace guard::testing
