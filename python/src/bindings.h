// Private header of the guard Python module (python/src): one bind_* per area,
// each in its own translation unit, and the shared helpers.
//
// Tensors cross by torch's own caster (torch/csrc/utils/pybind.h, the C++
// extension mechanism): a torch.Tensor argument is the same at::Tensor
// (same storage, same autograd history), a returned at::Tensor is wrapped, not
// copied. C++ data held in std::vector (rollout files) is handed over as a
// tensor that owns the moved vector (from_blob with a deleter): no copy either.
#pragma once

#include <ATen/ATen.h>
#include <torch/csrc/autograd/python_variable.h>
#include <torch/csrc/utils/pybind.h>

#include <cstdint>
#include <memory>
#include <vector>

namespace guard::python {

namespace py = pybind11;

void bind_core(py::module_& m);     // KVCache, heads, sampling, saliency, probe
void bind_monitor(py::module_& m);  // Detector, DetectorBundle, Monitor
void bind_rollouts(py::module_& m); // the rollout file reader
void bind_policy(py::module_& m);   // the C++ SmolVLA

// A tensor of `shape` over the moved vector (no copy); the vector lives as long as the tensor.
template <typename T>
at::Tensor vector_tensor(std::vector<T>&& data, std::vector<std::int64_t> shape, at::ScalarType dtype) {
  auto* owned = new std::vector<T>(std::move(data));
  std::int64_t numel = 1;
  for (auto s : shape) numel *= s;
  if (numel != static_cast<std::int64_t>(owned->size())) {
    const auto n = owned->size();
    delete owned;
    throw std::invalid_argument("vector_tensor: " + std::to_string(n) + " values for a shape of " +
                                std::to_string(numel));
  }
  if (owned->empty()) {
    delete owned;
    return at::empty(shape, at::TensorOptions().dtype(dtype));
  }
  return at::from_blob(
      owned->data(), shape, [owned](void*) { delete owned; }, at::TensorOptions().dtype(dtype));
}

}  // namespace guard::python
