// guard._core, part 4: the C++ SmolVLA (include/guard/policies/smolvla), to
// load a LeRobot folder and generate a chunk, e.g. to compare a Python policy
// with this one.
#include <pybind11/stl.h>

#include <memory>
#include <string>
#include <utility>

#include "bindings.h"
#include "guard/policies/smolvla/checkpoint.h"
#include "guard/policies/smolvla/checkpoint_config.h"
#include "guard/policies/smolvla/policy.h"
#include "guard/policies/smolvla/preprocess.h"
#include "guard/policies/smolvla/tokenizer.h"

namespace guard::python {
namespace {

// The fixed policy and its tokenizer (no per-episode state).
struct Policy {
  std::unique_ptr<smolvla::SmolVLA> model;
  smolvla::Tokenizer tokenizer;
  std::string dir;
};

// Images: (B, C, 3, h, w) float in [0, 1], or a list of C tensors (B, 3, h, w); the
// instruction as text, or already tokenised (tokens / token_mask defined).
smolvla::PrefixInputs prefix_inputs(Policy& p, const py::object& images, const std::string& instruction,
                                    const at::Tensor& state, const std::vector<bool>& camera_present,
                                    const at::Tensor& tokens = {}, const at::Tensor& token_mask = {}) {
  const auto& c = p.model->config();
  const auto side = c.prefix.vision.image_size;
  std::vector<at::Tensor> cams;
  if (THPVariable_Check(images.ptr())) {
    const auto t = images.cast<at::Tensor>();
    if (t.dim() != 5) throw std::invalid_argument("SmolVLA: images must be (B, C, 3, h, w) or a list of (B, 3, h, w)");
    for (std::int64_t i = 0; i < t.size(1); ++i) cams.push_back(t.select(1, i));
  } else {
    for (const auto& h : images) cams.push_back(h.cast<at::Tensor>());
  }
  if (static_cast<std::int64_t>(cams.size()) != c.prefix.n_cameras)
    throw std::invalid_argument("SmolVLA: " + std::to_string(cams.size()) + " camera images given, the policy has " +
                                std::to_string(c.prefix.n_cameras) + " cameras");
  if (state.dim() != 2 || state.size(1) != c.state_dim)
    throw std::invalid_argument("SmolVLA: state must be (B, " + std::to_string(c.state_dim) + ")");
  py::gil_scoped_release nogil;
  smolvla::PrefixInputs in;
  for (auto& x : cams) x = smolvla::preprocess_images(x.to(at::kFloat), side);
  in.images = at::stack(cams, 1);
  in.camera_present = camera_present;
  if (tokens.defined()) {
    in.tokens = tokens.to(at::kLong);
    in.token_mask = token_mask.to(at::kBool);
  } else {
    auto lang = smolvla::language_tensors(p.tokenizer.encode_task(instruction, c.tokenizer_max_length), state.size(0));
    in.tokens = std::move(lang.tokens);
    in.token_mask = std::move(lang.mask);
  }
  in.state = p.model->normalize_state(state.to(at::kFloat));
  return in;
}

}  // namespace

void bind_policy(py::module_& m) {
  py::class_<Policy>(m, "SmolVLA", "The C++ SmolVLA policy of a LeRobot folder (fixed; no per-episode state).")
      .def_static("load",
                  [](const std::string& dir) {
                    py::gil_scoped_release nogil;
                    auto p = std::make_unique<Policy>(Policy{smolvla::load_smolvla(dir),
                                                             smolvla::Tokenizer::from_file(smolvla::find_tokenizer_file(dir)),
                                                             dir});
                    return p;
                  },
                  py::arg("dir"), "Loads config.json, model.safetensors, the normaliser and the tokenizer of a folder.")
      .def_readonly("dir", &Policy::dir)
      .def_property_readonly("chunk_size", [](const Policy& p) { return p.model->config().expert.chunk_size; })
      .def_property_readonly("max_action_dim", [](const Policy& p) { return p.model->config().expert.max_action_dim; })
      .def_property_readonly("action_dim", [](const Policy& p) { return p.model->config().action_dim; })
      .def_property_readonly("state_dim", [](const Policy& p) { return p.model->config().state_dim; })
      .def_property_readonly("n_cameras", [](const Policy& p) { return p.model->config().prefix.n_cameras; })
      .def_property_readonly("image_size", [](const Policy& p) { return p.model->config().prefix.vision.image_size; })
      .def_property_readonly("num_steps", [](const Policy& p) { return p.model->config().num_steps; })
      .def_property_readonly("n_action_steps", [](const Policy& p) { return p.model->config().n_action_steps; })
      .def_property_readonly("camera_keys", [](const Policy& p) { return p.model->config().camera_keys; })
      .def_property_readonly("parameter_count", [](const Policy& p) { return p.model->parameter_count(); })
      .def_property_readonly(
          "expert", [](Policy& p) -> FlowActionHead& { return p.model->expert(); }, py::return_value_policy::reference_internal,
          "The action expert as a FlowActionHead (for GuardProbe / Monitor / saliency_pass).")
      .def("encode",
           [](Policy& p, const py::object& images, const std::string& instruction, const at::Tensor& state,
              const std::vector<bool>& camera_present) {
             auto in = prefix_inputs(p, images, instruction, state, camera_present);
             smolvla::PrefixOutput out;
             {
               py::gil_scoped_release nogil;
               at::NoGradGuard ng;
               out = p.model->encode(in);
             }
             py::dict d;
             d["cache"] = std::move(out.cache);
             d["hidden"] = out.hidden;
             d["pooled"] = out.pooled;
             return d;
           },
           py::arg("images"), py::arg("instruction"), py::arg("state"), py::arg("camera_present") = std::vector<bool>{},
           "The prefix pass: images (B, C, 3, h, w) in [0, 1] (or a list per camera), the instruction, the raw state "
           "(B, state_dim) -> dict(cache=KVCache, hidden, pooled).")
      .def("tokenize",
           [](const Policy& p, const std::string& instruction, std::int64_t batch) {
             auto lang = smolvla::language_tensors(
                 p.tokenizer.encode_task(instruction, p.model->config().tokenizer_max_length), batch);
             return py::make_tuple(lang.tokens, lang.mask);
           },
           py::arg("instruction"), py::arg("batch") = 1,
           "The language input: (tokens (B, L) int64, mask (B, L) bool), right-padded to tokenizer_max_length.")
      .def("encode_tokens",
           [](Policy& p, const py::object& images, const at::Tensor& tokens, const at::Tensor& token_mask,
              const at::Tensor& state, const std::vector<bool>& camera_present) {
             auto in = prefix_inputs(p, images, "", state, camera_present, tokens, token_mask);
             smolvla::PrefixOutput out;
             {
               py::gil_scoped_release nogil;
               at::NoGradGuard ng;
               out = p.model->encode(in);
             }
             py::dict d;
             d["cache"] = std::move(out.cache);
             d["hidden"] = out.hidden;
             d["pooled"] = out.pooled;
             return d;
           },
           py::arg("images"), py::arg("tokens"), py::arg("token_mask"), py::arg("state"),
           py::arg("camera_present") = std::vector<bool>{}, "encode() with the language already tokenised.")
      .def("sample",
           [](Policy& p, const KVCache& cache, const at::Tensor& noise) {
             py::gil_scoped_release nogil;
             at::NoGradGuard ng;
             return p.model->sample(cache, noise);
           },
           py::arg("cache"), py::arg("noise"), "The normalised, padded chunk (B, H, A) from noise (B, H, A).")
      .def("unnormalize_actions",
           [](const Policy& p, const at::Tensor& chunk) {
             at::NoGradGuard ng;
             return p.model->unnormalize_actions(chunk);
           },
           py::arg("chunk"))
      .def("generate",
           [](Policy& p, const py::object& images, const std::string& instruction, const at::Tensor& state,
              const at::Tensor& noise, const std::vector<bool>& camera_present) {
             auto in = prefix_inputs(p, images, instruction, state, camera_present);
             at::Tensor chunk, actions;
             {
               py::gil_scoped_release nogil;
               at::NoGradGuard ng;
               auto out = p.model->encode(in);
               chunk = p.model->sample(out.cache, noise);
               actions = p.model->unnormalize_actions(chunk);
             }
             return py::make_tuple(actions, chunk);
           },
           py::arg("images"), py::arg("instruction"), py::arg("state"), py::arg("noise"),
           py::arg("camera_present") = std::vector<bool>{},
           "One action generation: (actions (B, H, action_dim) unnormalised, chunk (B, H, A) normalised and padded).");
}

}  // namespace guard::python
