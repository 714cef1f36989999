// guard._core, part 2: the saved detector and the online monitor
// (include/guard/monitor.h).
#include <pybind11/stl.h>

#include <filesystem>
#include <string>
#include <utility>

#include "bindings.h"
#include "guard/monitor.h"

namespace guard::python {

void bind_monitor(py::module_& m) {
  py::class_<Detector>(m, "Detector", "A fitted detector (classifier, window, normaliser, conformal band).")
      .def_static("load",
                  [](const std::string& where) {
                    // a detector folder (guard fit-detector) holds DIR/detector.{json,safetensors}
                    namespace fs = std::filesystem;
                    const bool dir = fs::is_directory(where);
                    return Detector::load(dir ? (fs::path(where) / "detector").string() : where);
                  },
                  py::arg("path"), "Loads DIR/detector.{json,safetensors} of a detector folder, or PREFIX.{json,safetensors}.")
      .def_property_readonly("alpha", &Detector::alpha)
      .def_property_readonly("horizon", &Detector::horizon)
      .def_property_readonly("n_features", &Detector::n_features);

  py::class_<DetectorBundle>(m, "DetectorBundle",
                             "A deployable detector folder: the Detector plus the probe settings it was fitted with.")
      .def_static("load", &load_detector_bundle, py::arg("dir"))
      .def_readonly("detector", &DetectorBundle::detector)
      .def_readonly("probe", &DetectorBundle::probe)
      .def_readonly("policy_identity", &DetectorBundle::policy_identity)
      .def_readonly("n_action_steps", &DetectorBundle::n_action_steps)
      .def_readonly("gripper", &DetectorBundle::gripper)
      .def_readonly("info_json", &DetectorBundle::info_json)
      .def_readonly("digest", &DetectorBundle::digest)
      .def("probe_differences", &DetectorBundle::probe_differences, py::arg("other"));
  m.def("load_detector_bundle", &load_detector_bundle, py::arg("dir"));

  py::class_<MonitorStep>(m, "MonitorStep", "What one chunk step gives: the chunk, x_t, score, band, alarm.")
      .def_readonly("t", &MonitorStep::t)
      .def_readonly("actions", &MonitorStep::actions, "(1, H, A) the chunk to execute")
      .def_property_readonly("features", [](const MonitorStep& s) { return s.x; }, "[S, B, E, G, theta, c, b]")
      .def_readonly("score", &MonitorStep::q, "q_t")
      .def_readonly("band", &MonitorStep::tau, "tau_t (NaN while calibrating)")
      .def_readonly("calibrating", &MonitorStep::calibrating)
      .def_readonly("alarm", &MonitorStep::alarm)
      .def_readonly("alarmed", &MonitorStep::alarmed)
      .def_readonly("ok", &MonitorStep::ok)
      .def_readonly("warning", &MonitorStep::warning)
      .def("__repr__", [](const MonitorStep& s) {
        return "MonitorStep(t=" + std::to_string(s.t) + ", score=" + std::to_string(s.q) +
               ", band=" + std::to_string(s.tau) + ", alarm=" + (s.alarm ? "True" : "False") + ")";
      });

  py::class_<Monitor>(m, "Monitor", "GUARD online over a DetectorBundle (which it keeps alive); reset() per episode.")
      .def(py::init([](const DetectorBundle& bundle, std::size_t horizon, double alpha) {
             MonitorOptions o;
             o.horizon = horizon;
             o.alpha = alpha;
             return std::make_unique<Monitor>(bundle, o);
           }),
           py::arg("bundle"), py::arg("horizon") = 0, py::arg("alpha") = -1.0, py::keep_alive<1, 2>())
      .def("reset", &Monitor::reset, py::arg("episode_seed"))
      .def("step", &Monitor::step, py::arg("head"), py::arg("cache"), py::arg("noise"),
           py::call_guard<py::gil_scoped_release>(),
           "One chunk step: samples the chunk from noise (1, H, A) with the saliency pass, probes it, scores x_t.")
      .def("observe", &Monitor::observe, py::arg("probe_step"))
      .def_property_readonly("warnings", [](const Monitor& mon) { return mon.probe().warnings().summary(); })
      .def_property_readonly("steps", [](const Monitor& mon) { return mon.state().steps(); })
      .def_property_readonly("first_alarm_step", [](const Monitor& mon) { return mon.state().first_alarm_step(); });
}

}  // namespace guard::python
