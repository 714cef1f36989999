// Test helper: call a loader on a FIFO without letting a regression hang the
// test (opening a FIFO for reading blocks until a writer appears).
#pragma once

#include <fcntl.h>
#include <gtest/gtest.h>
#include <unistd.h>

#include <chrono>
#include <exception>
#include <functional>
#include <future>
#include <string>

namespace guard_test {

// The message of what f() throws ("" when nothing), f run on a thread: if f is
// still blocked after 10 s (it opened the FIFO before checking the file type),
// the test fails and the FIFO is opened for writing until f returns, so the
// test ends instead of hanging.
inline std::string error_without_hanging(const std::string& fifo, const std::function<void()>& f) {
  auto result = std::async(std::launch::async, [f] {
    try {
      f();
    } catch (const std::exception& e) {
      return std::string(e.what());
    }
    return std::string();
  });
  if (result.wait_for(std::chrono::seconds(10)) != std::future_status::ready) {
    ADD_FAILURE() << "blocked on the FIFO " << fifo << " (opened before checking the file type)";
    while (result.wait_for(std::chrono::milliseconds(50)) != std::future_status::ready) {
      const int fd = ::open(fifo.c_str(), O_WRONLY | O_NONBLOCK);
      if (fd >= 0) ::close(fd);
    }
  }
  return result.get();
}

}  // namespace guard_test
