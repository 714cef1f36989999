// GUARD online: probe -> detector (see include/guard/detect/guard_monitor.h).
#include "guard/detect/guard_monitor.h"

#include <cmath>

namespace guard {

Monitor::Monitor(const DetectorBundle& bundle, const MonitorOptions& options)
    : bundle_(&bundle), probe_(bundle.probe), state_(bundle.detector, options) {}

void Monitor::reset(std::uint64_t episode_seed) {
  probe_.reset(episode_seed);
  state_.reset();
}

MonitorStep Monitor::step(FlowActionHead& head, const KVCache& cache, const at::Tensor& noise) {
  SaliencyPass pass;
  const ProbeStep ps = probe_.step(head, cache, noise, &pass);
  MonitorStep out = observe(ps);
  out.actions = pass.actions;
  return out;
}

MonitorStep Monitor::observe(const ProbeStep& ps) {
  MonitorStep out;
  out.x = ps.features();
  out.ok = ps.ok;
  out.warning = ps.error;
  std::array<float, 7> xf;
  for (std::size_t i = 0; i < xf.size(); ++i) xf[i] = static_cast<float>(out.x[i]);
  const MonitorOutput m = state_.step(xf.data());
  out.t = m.t;
  out.q = m.q;
  out.tau = m.threshold;
  out.calibrating = m.calibrating;
  out.alarm = m.alarm;
  out.alarmed = m.alarmed;
  return out;
}

}  // namespace guard
