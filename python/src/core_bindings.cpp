// guard._core, part 1: the KV cache, action heads (C++ ones and a Python
// callable wrapped as a FlowActionHead), sampling, saliency and the probe.
#include <pybind11/stl.h>

#include <sstream>
#include <stdexcept>
#include <string>
#include <utility>

#include "bindings.h"
#include "guard/core/analytic_head.h"
#include "guard/core/flow_sampler.h"
#include "guard/core/kv_cache.h"
#include "guard/probe/config.h"
#include "guard/probe/guard_probe.h"
#include "guard/probe/saliency.h"

namespace guard::python {
namespace {

// A Python callable velocity(x_t, t, cache) -> v as GUARD's action head. The
// probe calls it with the GIL released (the bindings of step/saliency drop it),
// so every call takes the GIL first; autograd runs through whatever torch
// operations the callable performs, so saliency reaches the cache tensors.
class PythonHead : public FlowActionHead {
 public:
  PythonHead(py::object velocity, std::int64_t chunk_size, std::int64_t action_dim, std::int64_t executed_action_dim)
      : velocity_(std::move(velocity)), chunk_size_(chunk_size), action_dim_(action_dim),
        executed_(executed_action_dim > 0 ? executed_action_dim : action_dim) {
    if (chunk_size_ <= 0 || action_dim_ <= 0 || executed_ > action_dim_)
      throw std::invalid_argument("PythonHead: need chunk_size > 0, action_dim > 0 and executed_action_dim <= action_dim (got " +
                                  std::to_string(chunk_size_) + ", " + std::to_string(action_dim_) + ", " +
                                  std::to_string(executed_) + ")");
  }
  ~PythonHead() override {
    py::gil_scoped_acquire gil;
    velocity_ = py::object();
  }

  at::Tensor velocity(const at::Tensor& x_t, const at::Tensor& t, const KVCache& cache, AttentionTap* tap) override {
    py::gil_scoped_acquire gil;
    // the cache goes over as a copy of its tensor handles (same storage and autograd graph)
    py::object out = velocity_(x_t, t, py::cast(cache));
    at::Tensor v, probs;
    if (py::isinstance<py::tuple>(out) && py::len(out) == 2) {  // (v, final-layer attention)
      auto tup = out.cast<py::tuple>();
      out = tup[0];
      if (!tup[1].is_none()) probs = as_tensor(tup[1], "attention");
    }
    v = as_tensor(out, "velocity");
    if (v.sizes() != x_t.sizes()) {
      std::ostringstream os;
      os << "PythonHead: the velocity callable returned shape " << v.sizes() << " for x_t of shape " << x_t.sizes();
      throw std::invalid_argument(os.str());
    }
    if (tap) {
      const auto N = cache.n_positions();
      if (probs.defined()) {
        if (probs.dim() != 4 || probs.size(0) != x_t.size(0) || probs.size(3) != N) {
          std::ostringstream os;
          os << "PythonHead: the attention must be (B, heads, Q, N) = (" << x_t.size(0) << ", *, *, " << N
             << "), got " << probs.sizes();
          throw std::invalid_argument(os.str());
        }
        tap->probs = probs.detach().to(at::kFloat);
      } else {
        // no attention from the callable: uniform over the attendable positions (E = log N_valid)
        ++uniform_attention_;
        auto mask = cache.attend_mask().to(at::kFloat);
        tap->probs = (mask / mask.sum().clamp_min(1.0)).view({1, 1, 1, N}).expand({x_t.size(0), 1, x_t.size(1), N});
      }
    }
    return v.scalar_type() == x_t.scalar_type() ? v : v.to(x_t.scalar_type());
  }
  // Calls that returned no attention while the probe needed it (E then read a uniform attention).
  std::int64_t uniform_attention_calls() const { return uniform_attention_; }
  std::int64_t chunk_size() const override { return chunk_size_; }
  std::int64_t action_dim() const override { return action_dim_; }
  std::int64_t executed_action_dim() const override { return executed_; }
  const py::object& callable() const { return velocity_; }

 private:
  static at::Tensor as_tensor(const py::handle& h, const char* what) {
    if (!THPVariable_Check(h.ptr()))
      throw std::invalid_argument(std::string("PythonHead: the ") + what + " returned by the callable is " +
                                  std::string(py::str(h.get_type())) + ", not a torch.Tensor");
    return h.cast<at::Tensor>();
  }

  py::object velocity_;
  std::int64_t chunk_size_, action_dim_, executed_;
  std::int64_t uniform_attention_ = 0;
};

TokenKind kind_of(const py::handle& h) {
  if (py::isinstance<TokenKind>(h)) return h.cast<TokenKind>();
  if (py::isinstance<py::str>(h)) {
    const auto s = h.cast<std::string>();
    for (auto k : {TokenKind::kVisual, TokenKind::kLanguage, TokenKind::kOther, TokenKind::kPadding})
      if (s == token_kind_name(k)) return k;
    throw std::invalid_argument("KVCache: kind \"" + s + "\" is not one of visual, language, other, padding");
  }
  const auto v = h.cast<int>();
  if (v < 0 || v > 3) throw std::invalid_argument("KVCache: kind " + std::to_string(v) + " is not in 0..3");
  return static_cast<TokenKind>(v);
}

// kinds: a sequence of TokenKind / "visual"... / 0..3, or an integer tensor (N).
std::vector<TokenKind> kinds_of(const py::object& kinds) {
  std::vector<TokenKind> out;
  if (THPVariable_Check(kinds.ptr())) {
    const auto t = kinds.cast<at::Tensor>().to(at::kLong).contiguous().cpu();
    if (t.dim() != 1) throw std::invalid_argument("KVCache: kinds must be one label per position (N), got a tensor of rank " +
                                                  std::to_string(t.dim()));
    for (std::int64_t i = 0; i < t.size(0); ++i) out.push_back(kind_of(py::int_(t[i].item<std::int64_t>())));
    return out;
  }
  for (const auto& h : kinds) out.push_back(kind_of(h));
  return out;
}

KVCache make_cache(std::vector<at::Tensor> keys, std::vector<at::Tensor> values, const py::object& kinds) {
  KVCache c;
  c.keys = std::move(keys);
  c.values = std::move(values);
  c.kinds = kinds_of(kinds);
  c.validate(/*check_finite=*/false);  // NaN is the loop's business (counted), not a construction error
  return c;
}

py::dict pass_dict(SaliencyPass&& p) {
  py::dict d;
  d["actions"] = p.actions;
  d["saliency"] = p.saliency;
  d["grad_steps"] = p.grad_steps;
  d["grad_keys"] = p.grad_keys;
  d["grad_values"] = p.grad_values;
  return d;
}

}  // namespace

void bind_core(py::module_& m) {
  py::enum_<TokenKind>(m, "TokenKind", "Modality label of one cache position.")
      .value("visual", TokenKind::kVisual)
      .value("language", TokenKind::kLanguage)
      .value("other", TokenKind::kOther)
      .value("padding", TokenKind::kPadding);

  py::class_<KVCache>(m, "KVCache",
                      "Per-layer keys and values, each (B, H_kv, N, D) float32, and one modality label per position.\n"
                      "The tensors are the caller's own (no copy); construction checks shapes and labels.")
      .def(py::init(&make_cache), py::arg("keys"), py::arg("values"), py::arg("kinds"),
           "keys, values: lists of L tensors (B, H_kv, N, D); kinds: N labels (TokenKind, 'visual'/'language'/'other'/"
           "'padding', 0..3, or an integer tensor).")
      .def_readonly("keys", &KVCache::keys)
      .def_readonly("values", &KVCache::values)
      .def_property_readonly("kinds", [](const KVCache& c) { return c.kinds; })
      .def_property_readonly("n_layers", &KVCache::n_layers)
      .def_property_readonly("batch", &KVCache::batch)
      .def_property_readonly("n_kv_heads", &KVCache::n_kv_heads)
      .def_property_readonly("n_positions", &KVCache::n_positions)
      .def_property_readonly("head_dim", &KVCache::head_dim)
      .def("problems", &KVCache::problems, py::arg("check_finite") = true)
      .def("all_finite", &KVCache::all_finite)
      .def("positions", &KVCache::positions, py::arg("kind"), "Indices of the positions labelled kind.")
      .def("clone", &KVCache::clone, "Deep copy.")
      .def("repeat_batch", &KVCache::repeat_batch, py::arg("n"))
      .def("select_batch", &KVCache::select_batch, py::arg("b"))
      .def("__repr__", [](const KVCache& c) {
        std::ostringstream os;
        os << "KVCache(layers=" << c.n_layers() << ", batch=" << (c.keys.empty() ? 0 : c.batch())
           << ", positions=" << c.n_positions() << ", visual=" << c.positions(TokenKind::kVisual).size()
           << ", language=" << c.positions(TokenKind::kLanguage).size() << ")";
        return os.str();
      });

  py::class_<FlowActionHead>(m, "FlowActionHead", "A flow-matching action head: velocity(x_t, t, cache) -> v (B, H, A).")
      .def("velocity", [](FlowActionHead& h, const at::Tensor& x, const at::Tensor& t,
                          const KVCache& c) { return h.velocity(x, t, c, nullptr); },
           py::arg("x_t"), py::arg("t"), py::arg("cache"), py::call_guard<py::gil_scoped_release>())
      .def("__call__", [](FlowActionHead& h, const at::Tensor& x, const at::Tensor& t,
                          const KVCache& c) { return h.velocity(x, t, c, nullptr); },
           py::arg("x_t"), py::arg("t"), py::arg("cache"), py::call_guard<py::gil_scoped_release>())
      .def("velocity_with_attention",
           [](FlowActionHead& h, const at::Tensor& x, const at::Tensor& t, const KVCache& c) {
             AttentionTap tap;
             at::Tensor v;
             {
               py::gil_scoped_release nogil;
               v = h.velocity(x, t, c, &tap);
             }
             return py::make_tuple(v, tap.probs);
           },
           py::arg("x_t"), py::arg("t"), py::arg("cache"),
           "(velocity, final-layer attention (B, heads, Q, N) over the cache positions) as the probe reads them.")
      .def_property_readonly("chunk_size", &FlowActionHead::chunk_size)
      .def_property_readonly("action_dim", &FlowActionHead::action_dim)
      .def_property_readonly("executed_action_dim", &FlowActionHead::executed_action_dim);

  py::class_<PythonHead, FlowActionHead>(
      m, "PythonHead",
      "A Python callable velocity(x_t, t, cache) -> v or (v, attention) as GUARD's action head.\n"
      "attention: the final layer's probabilities from the action queries to the N cache positions\n"
      "(B, heads, Q, N), normalised over N; the probe's entropy E reads it (without it, a uniform one).\n"
      "x_t (B, H, A), t (B), cache a KVCache whose batch may be larger than the caller's (the probe batches\n"
      "counterfactual caches); autograd runs through the callable, so it must be differentiable in the cache.")
      .def(py::init<py::object, std::int64_t, std::int64_t, std::int64_t>(), py::arg("velocity"), py::arg("chunk_size"),
           py::arg("action_dim"), py::arg("executed_action_dim") = 0)
      .def_property_readonly("callable", &PythonHead::callable)
      .def_property_readonly("uniform_attention_calls", &PythonHead::uniform_attention_calls,
                             "Probe calls where the callable returned no attention (E read a uniform one).");

  py::class_<AnalyticHeadConfig>(m, "AnalyticHeadConfig")
      .def(py::init([](std::int64_t chunk_size, std::int64_t action_dim, std::int64_t n_heads, std::int64_t head_dim,
                       std::int64_t executed_action_dim) {
             return AnalyticHeadConfig{chunk_size, action_dim, n_heads, head_dim, executed_action_dim};
           }),
           py::arg("chunk_size") = 4, py::arg("action_dim") = 3, py::arg("n_heads") = 2, py::arg("head_dim") = 5,
           py::arg("executed_action_dim") = 0)
      .def_readwrite("chunk_size", &AnalyticHeadConfig::chunk_size)
      .def_readwrite("action_dim", &AnalyticHeadConfig::action_dim)
      .def_readwrite("n_heads", &AnalyticHeadConfig::n_heads)
      .def_readwrite("head_dim", &AnalyticHeadConfig::head_dim)
      .def_readwrite("executed_action_dim", &AnalyticHeadConfig::executed_action_dim);

  py::class_<AnalyticHead, FlowActionHead>(m, "AnalyticHead",
                                           "The one-layer cross-attention reference head (core/analytic_head.h).")
      .def(py::init<const AnalyticHeadConfig&, std::uint64_t>(), py::arg("config"), py::arg("seed"))
      .def_property_readonly("wq", &AnalyticHead::wq, "(n_heads, D, A)")
      .def_property_readonly("wt", &AnalyticHead::wt, "(n_heads, D)")
      .def_property_readonly("wo", &AnalyticHead::wo, "(A, n_heads * D)")
      .def_property_readonly("wx", &AnalyticHead::wx, "(A, A)");

  m.def("sample_flow", &sample_flow, py::arg("head"), py::arg("cache"), py::arg("noise"), py::arg("n_steps") = 10,
        py::arg("n_grad_steps") = 0, py::call_guard<py::gil_scoped_release>(),
        "The chunk (B, H, A) after n_steps Euler steps from noise (t = 1) to t = 0.");
  m.def("flow_step_time", &flow_step_time, py::arg("k"), py::arg("n_steps"));
  m.def("gaussian_noise", &gaussian_noise, py::arg("shape"), py::arg("seed"),
        "Standard-normal noise from an explicit seed (the same seed gives the same tensor).");
  m.def("saliency_pass",
        [](FlowActionHead& head, const KVCache& cache, const at::Tensor& noise, int n_steps, int grad_steps) {
          SaliencyPass p;
          {
            py::gil_scoped_release nogil;
            p = saliency_pass(head, cache, noise, n_steps, grad_steps, nullptr);
          }
          return pass_dict(std::move(p));
        },
        py::arg("head"), py::arg("cache"), py::arg("noise"), py::arg("n_steps") = 10, py::arg("grad_steps") = 10,
        "Samples the chunk and back-propagates ||executed chunk|| to the cache: dict with actions (1, H, A), "
        "saliency (N), grad_steps, grad_keys, grad_values.");

  py::enum_<SelectionMode>(m, "SelectionMode")
      .value("top", SelectionMode::kTop)
      .value("random", SelectionMode::kRandom)
      .value("least", SelectionMode::kLeast);

  const ProbeConfig d;
  py::class_<ProbeConfig>(m, "ProbeConfig", "GUARD probe settings with the paper's defaults (probe/config.h).")
      .def(py::init([](double rho_vis, double rho_lang, py::object selection, double lambda_p, double gamma, double mu,
                       int calib_start, int calib_end, double eps, int n_flow_steps, int saliency_steps,
                       std::uint64_t seed) {
             ProbeConfig c;
             c.rho_vis = rho_vis;
             c.rho_lang = rho_lang;
             c.selection = py::isinstance<py::str>(selection) ? parse_selection_mode(selection.cast<std::string>())
                                                              : selection.cast<SelectionMode>();
             c.lambda_p = lambda_p;
             c.gamma = gamma;
             c.mu = mu;
             c.calib_start = calib_start;
             c.calib_end = calib_end;
             c.eps = eps;
             c.n_flow_steps = n_flow_steps;
             c.saliency_steps = saliency_steps;
             c.seed = seed;
             return c;
           }),
           py::arg("rho_vis") = d.rho_vis, py::arg("rho_lang") = d.rho_lang, py::arg("selection") = "top",
           py::arg("lambda_p") = d.lambda_p, py::arg("gamma") = d.gamma, py::arg("mu") = d.mu,
           py::arg("calib_start") = d.calib_start, py::arg("calib_end") = d.calib_end, py::arg("eps") = d.eps,
           py::arg("n_flow_steps") = d.n_flow_steps, py::arg("saliency_steps") = d.saliency_steps,
           py::arg("seed") = d.seed)
      .def_readwrite("rho_vis", &ProbeConfig::rho_vis)
      .def_readwrite("rho_lang", &ProbeConfig::rho_lang)
      .def_readwrite("selection", &ProbeConfig::selection)
      .def_readwrite("lambda_p", &ProbeConfig::lambda_p)
      .def_readwrite("gamma", &ProbeConfig::gamma)
      .def_readwrite("mu", &ProbeConfig::mu)
      .def_readwrite("calib_start", &ProbeConfig::calib_start)
      .def_readwrite("calib_end", &ProbeConfig::calib_end)
      .def_readwrite("eps", &ProbeConfig::eps)
      .def_readwrite("n_flow_steps", &ProbeConfig::n_flow_steps)
      .def_readwrite("saliency_steps", &ProbeConfig::saliency_steps)
      .def_readwrite("seed", &ProbeConfig::seed)
      .def("problems", &ProbeConfig::problems)
      .def("validate", &ProbeConfig::validate);

  py::class_<ProbeStep>(m, "ProbeStep", "One chunk step of the probe: S, B, E, G, theta, c, b and the raw responses.")
      .def_readonly("t", &ProbeStep::t)
      .def_readonly("S", &ProbeStep::S)
      .def_readonly("B", &ProbeStep::B)
      .def_readonly("E", &ProbeStep::E)
      .def_readonly("G", &ProbeStep::G)
      .def_readonly("theta", &ProbeStep::theta)
      .def_readonly("c", &ProbeStep::c)
      .def_readonly("b", &ProbeStep::b)
      .def_readonly("norm_plus", &ProbeStep::norm_plus)
      .def_readonly("diff_vis", &ProbeStep::diff_vis)
      .def_readonly("diff_lang", &ProbeStep::diff_lang)
      .def_readonly("diff_both", &ProbeStep::diff_both)
      .def_property_readonly("selected_visual", [](const ProbeStep& s) { return s.selection.visual; })
      .def_property_readonly("selected_language", [](const ProbeStep& s) { return s.selection.language; })
      .def_readonly("ok", &ProbeStep::ok)
      .def_readonly("error", &ProbeStep::error)
      .def("features", [](const ProbeStep& s) { return s.features(); }, "[S, B, E, G, theta, c, b]");

  m.attr("FEATURE_NAMES") = py::make_tuple("S", "B", "E", "G", "theta", "c", "b");

  py::class_<GuardProbe>(m, "GuardProbe", "The probe of one episode (reset() at every episode).")
      .def(py::init<const ProbeConfig&>(), py::arg("config"))
      .def("reset", &GuardProbe::reset, py::arg("episode_seed"))
      .def("step",
           [](GuardProbe& p, FlowActionHead& head, const KVCache& cache, const at::Tensor& noise, bool return_pass)
               -> py::object {
             SaliencyPass pass;
             ProbeStep s;
             {
               py::gil_scoped_release nogil;
               s = p.step(head, cache, noise, &pass);
             }
             if (!return_pass) return py::cast(std::move(s));
             return py::make_tuple(std::move(s), pass_dict(std::move(pass)));
           },
           py::arg("head"), py::arg("cache"), py::arg("noise"), py::arg("return_pass") = false,
           "One chunk step from noise (1, H, A): ProbeStep, or (ProbeStep, pass dict) with return_pass.")
      .def_property_readonly("config", &GuardProbe::config)
      .def_property_readonly("warnings", [](const GuardProbe& p) { return p.warnings().summary(); })
      .def_property_readonly("probe_noise", &GuardProbe::probe_noise);
}

}  // namespace guard::python
