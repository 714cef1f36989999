// One monitored episode through GUARD's public API, as a user's robot loop
// would run it: a SmolVLA policy folder, a detector folder (guard fit-detector),
// the simulator standing in for the robot.
//
//   monitor_loop POLICY_DIR DETECTOR_DIR [TASK] [SEED]
//
// Prints one line per chunk step (q_t, tau_t, alarm) and a summary line
// "episode: task T, N chunk steps, success S, first alarm at t (or none)".
#include <guard/monitor.h>
#include <guard/rollout/runner.h>
#include <guard/rollout/loop_policy_loader.h>
#include <guard/sim/env.h>

#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <exception>
#include <string>

int main(int argc, char** argv) {
  if (argc < 3) {
    std::fprintf(stderr, "usage: %s POLICY_DIR DETECTOR_DIR [TASK] [SEED]\n", argv[0]);
    return 2;
  }
  try {
    const std::string task = argc > 3 ? argv[3] : "press_button";
    const std::uint64_t seed = argc > 4 ? std::strtoull(argv[4], nullptr, 10) : 0;

    // fixed for the run: the detector and the policy, deployed as the detector's streams were
    // (its actions per chunk and grip mode: guard demo's tabletop-goal runs use the binary grip)
    const guard::DetectorBundle bundle = guard::load_detector_bundle(argv[2]);
    const auto grip = bundle.gripper.empty() ? guard::rollout::GripperMode::kContinuous  // older folders: continuous
                                             : guard::rollout::parse_gripper_mode(bundle.gripper);
    auto policy = guard::rollout::load_loop_policy(argv[1], bundle.n_action_steps, grip);  // SmolVLA or Pi0 folder
    if (!bundle.policy_identity.empty() && policy->identity() != bundle.policy_identity) {
      std::fprintf(stderr, "monitor_loop: the detector was fitted on policy %s; this folder, with the %s grip, is %s\n",
                   bundle.policy_identity.c_str(), guard::rollout::gripper_mode_name(grip), policy->identity().c_str());
      return 1;
    }
    if (policy->n_flow_steps() != bundle.probe.n_flow_steps) {
      std::fprintf(stderr, "monitor_loop: the detector was fitted with K = %d flow steps, the policy has %d\n",
                   bundle.probe.n_flow_steps, policy->n_flow_steps());
      return 1;
    }

    // per episode: the simulator, the monitor's state
    guard::sim::EnvConfig ec;
    ec.task_id = task;
    ec.variation = guard::sim::VariationConfig::evaluation();
    guard::sim::Env env(ec);
    const std::uint64_t episode_seed = guard::rollout::episode_seed(seed, 0);
    guard::Monitor monitor(bundle);
    monitor.reset(episode_seed);
    guard::sim::Observation obs = env.reset(episode_seed);

    const auto H = policy->chunk_size(), A = policy->action_dim();
    long first_alarm = -1;
    int t = 0;
    while (!env.done()) {
      const guard::rollout::EncodedObservation enc = policy->encode(obs);
      const guard::MonitorStep s =
          monitor.step(policy->head_for(enc), enc.cache, guard::rollout::chunk_noise(episode_seed, t, H, A));
      std::printf("t %3d  q %.4f  tau %s  %s\n", t, s.q, std::isnan(s.tau) ? "  (calibrating)" : std::to_string(s.tau).c_str(),
                  s.alarm ? "ALARM" : "");
      if (s.alarm && first_alarm < 0) first_alarm = t;
      const auto actions = policy->to_env_actions(s.actions, static_cast<int>(H));
      for (int i = 0; i < policy->n_action_steps() && !env.done(); ++i) obs = env.step(actions[static_cast<std::size_t>(i)]);
      ++t;
    }
    std::printf("episode: task %s, %d chunk steps, success %d, first alarm %s\n", task.c_str(), t, env.success() ? 1 : 0,
                first_alarm < 0 ? "none" : ("at " + std::to_string(first_alarm)).c_str());
    return 0;
  } catch (const std::exception& e) {
    std::fprintf(stderr, "monitor_loop: error: %s\n", e.what());
    return 1;
  }
}
