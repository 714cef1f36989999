// guard._core: the C++ extension under the Python package `guard`
// (python/guard/__init__.py imports torch first, then this module).
#include <ATen/Parallel.h>

#include "bindings.h"

PYBIND11_MODULE(_core, m) {
  m.doc() = "GUARD's C++ monitor (KV cache, probe, detector, monitor, rollout reader, SmolVLA) over torch tensors";
  guard::python::bind_core(m);
  guard::python::bind_monitor(m);
  guard::python::bind_rollouts(m);
  guard::python::bind_policy(m);
}
