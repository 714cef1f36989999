// GUARD online: probe -> detector (see include/guard/detect/guard_monitor.h).
#include "guard/detect/guard_monitor.h"

#include <ATen/Parallel.h>

#include <chrono>
#include <cmath>
#include <stdexcept>
#include <utility>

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

AsyncMonitor::AsyncMonitor(const DetectorBundle& bundle, const MonitorOptions& options)
    : monitor_(bundle, options), worker_([this] { work(); }) {}

AsyncMonitor::~AsyncMonitor() {
  {
    std::lock_guard<std::mutex> lock(mu_);
    stop_ = true;
  }
  cv_.notify_all();
  worker_.join();
}

void AsyncMonitor::work() {
  try {
    at::set_num_threads(1);  // the loop's thread keeps the other core
  } catch (...) {
  }
  std::unique_lock<std::mutex> lock(mu_);
  for (;;) {
    cv_.wait(lock, [this] { return stop_ || has_job_; });
    if (stop_) return;
    has_job_ = false;
    MonitorStep out;
    std::exception_ptr err;
    try {
      FlowActionHead* head = head_;
      const KVCache cache = cache_;
      const at::Tensor noise = noise_;
      lock.unlock();
      out = monitor_.step(*head, cache, noise);
    } catch (...) {
      err = std::current_exception();
    }
    if (!lock.owns_lock()) lock.lock();
    result_ = std::move(out);
    error_ = err;
    has_result_ = true;
    cv_.notify_all();
  }
}

void AsyncMonitor::reset(std::uint64_t episode_seed) {
  std::unique_lock<std::mutex> lock(mu_);
  cv_.wait(lock, [this] { return collected_ || has_result_; });
  has_result_ = false;
  collected_ = true;
  error_ = nullptr;
  monitor_.reset(episode_seed);
}

void AsyncMonitor::submit(FlowActionHead& head, const KVCache& cache, const at::Tensor& noise) {
  {
    std::lock_guard<std::mutex> lock(mu_);
    if (!collected_) throw std::logic_error("AsyncMonitor::submit: the previous step's result() was not collected");
    head_ = &head;
    cache_ = cache;
    noise_ = noise;
    has_job_ = true;
    has_result_ = false;
    collected_ = false;
  }
  cv_.notify_all();
}

bool AsyncMonitor::ready() const {
  std::lock_guard<std::mutex> lock(mu_);
  return collected_ || has_result_;
}

MonitorStep AsyncMonitor::result() {
  std::unique_lock<std::mutex> lock(mu_);
  if (collected_) throw std::logic_error("AsyncMonitor::result: no step in flight (submit first)");
  if (!has_result_) {
    const auto t0 = std::chrono::steady_clock::now();
    cv_.wait(lock, [this] { return has_result_; });
    waited_ms_ += std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
    ++waits_;
  }
  has_result_ = false;
  collected_ = true;
  if (error_) std::rethrow_exception(std::exchange(error_, nullptr));
  return std::move(result_);
}

}  // namespace guard
