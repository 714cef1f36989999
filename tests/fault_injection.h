// Fault injection below HDF5 for crash tests. Include in exactly one source file
// of a test binary: it defines pwrite, which then replaces libc's for libhdf5 and
// guard_io's journal (the executable's symbol wins). Armed with a budget, the
// process ends with _exit(77) at that pwrite (no destructor, no HDF5 flush: as a
// SIGKILL would), optionally after writing half the buffer (a torn write).
#pragma once

#include <dlfcn.h>
#include <sys/types.h>
#include <sys/wait.h>
#include <unistd.h>

#include <atomic>

namespace guard::testing {

inline std::atomic<long> g_pwrite_budget{-1};  // < 0: off
inline std::atomic<long> g_pwrite_calls{0};
inline std::atomic<bool> g_pwrite_torn{false};

// Exit code of a process ended by the injector.
inline constexpr int kKilledExit = 77;

// pwrite calls so far in this process.
inline long pwrite_calls() { return g_pwrite_calls.load(); }

// Runs fn in a forked child ended at its budget-th pwrite (0 = the first); returns the
// child's exit code (kKilledExit when the injector ended it, 0 when fn finished first,
// 3 when fn threw).
template <class Fn>
int run_killed_at_pwrite(long budget, bool torn, Fn fn) {
  const pid_t pid = fork();
  if (pid == 0) {
    g_pwrite_torn = torn;
    g_pwrite_budget = budget;
    try {
      fn();
    } catch (...) {
      _exit(3);
    }
    _exit(0);
  }
  int status = 0;
  waitpid(pid, &status, 0);
  return WIFEXITED(status) ? WEXITSTATUS(status) : -1;
}

}  // namespace guard::testing

extern "C" ssize_t pwrite(int fd, const void* buf, size_t n, off_t off) {
  using Fn = ssize_t (*)(int, const void*, size_t, off_t);
  static Fn real = reinterpret_cast<Fn>(dlsym(RTLD_NEXT, "pwrite"));
  ++guard::testing::g_pwrite_calls;
  if (guard::testing::g_pwrite_budget.load() >= 0 && guard::testing::g_pwrite_budget-- == 0) {
    if (guard::testing::g_pwrite_torn.load() && n > 1) real(fd, buf, n / 2, off);
    _exit(guard::testing::kKilledExit);
  }
  return real(fd, buf, n, off);
}
