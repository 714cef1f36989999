// The one header a user of GUARD's online monitor includes.
//
//   #include <guard/monitor.h>
//
//   const guard::DetectorBundle bundle = guard::load_detector_bundle("detector_dir");  // guard fit-detector --out
//   guard::Monitor monitor(bundle);            // per episode (reset() between episodes)
//   monitor.reset(episode_seed);
//   while (!done) {
//     // the policy encodes the observation into its KV cache; head = its flow action expert
//     guard::MonitorStep s = monitor.step(head, cache, noise);   // noise: (1, H, A)
//     execute(s.actions);                                         // the chunk, as the policy samples it
//     if (s.alarm) stop_robot();                                  // q_t > tau_t after calibration
//   }
//
// DetectorBundle: detect/detector_bundle.h; Monitor and MonitorStep: detect/guard_monitor.h;
// the detector-only state (features computed elsewhere): detect/monitor.h.
#pragma once

#include "guard/detect/detector_bundle.h"
#include "guard/detect/guard_monitor.h"
#include "guard/detect/monitor.h"
