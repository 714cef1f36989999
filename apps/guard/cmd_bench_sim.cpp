// guard bench sim: throughput of the tabletop simulator on this machine:
// physics steps/s (mj_step, 2 ms each), control steps/s without rendering
// (25 physics steps + state readout), rendered observations/s (both cameras
// at the given size, the cost of Env::observe), and control steps/s with
// rendering (what a policy rollout or demo collection sees).
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <memory>
#include <nlohmann/json.hpp>
#include <string>
#include <vector>

#include "command.h"
#include "guard/sim/env.h"
#include "guard/sim/expert.h"

namespace {

struct Options {
  std::string task = "pick_place_bowl";
  std::vector<int> sizes = {64, 128};
  double seconds = 2.0;  // per measurement
  int llvmpipe_threads = -1;  // >= 0: sets LP_NUM_THREADS before the first GL context (0 = render in the calling thread)
  bool json = false;
};

using Clock = std::chrono::steady_clock;
double since(Clock::time_point t) { return std::chrono::duration<double>(Clock::now() - t).count(); }

// runs fn repeatedly for about `seconds`, returns calls per second
template <class Fn>
double rate(double seconds, Fn fn) {
  fn();  // warm-up
  long n = 0;
  const auto t0 = Clock::now();
  double el = 0;
  do {
    for (int i = 0; i < 10; ++i) fn();
    n += 10;
    el = since(t0);
  } while (el < seconds);
  return n / el;
}

void run(const Options& o) {
  using namespace guard::sim;
  if (o.llvmpipe_threads >= 0) setenv("LP_NUM_THREADS", std::to_string(o.llvmpipe_threads).c_str(), 1);
  const char* lp = std::getenv("LP_NUM_THREADS");
  double load = -1;
  if (std::FILE* f = std::fopen("/proc/loadavg", "r")) {
    if (std::fscanf(f, "%lf", &load) != 1) load = -1;
    std::fclose(f);
  }
  nlohmann::json out = {{"benchmark", "sim"},
                        {"task", o.task},
                        {"gl_backend", gl_backend()},
                        {"physics_threads", 1},
                        {"llvmpipe_threads", lp ? std::string(lp) : std::string("mesa default (one per core)")},
                        {"load_average_1min", load}};
  {
    EnvConfig c;
    c.task_id = o.task;
    c.render = false;
    Env env(c);
    env.reset(1);
    out["physics_steps_per_s"] = rate(o.seconds, [&] { env.physics_step(); });
    // control steps driven by the scripted expert (contacts and grasps included)
    auto expert = make_expert(o.task);
    env.reset(1);
    expert->reset();
    std::uint64_t seed = 1;
    out["control_steps_per_s_no_render"] = rate(o.seconds, [&] {
      if (env.done()) {
        env.reset(++seed);
        expert->reset();
      }
      env.step(expert->act(env.world_state()));
    });
  }
  nlohmann::json sizes = nlohmann::json::array();
  for (int size : o.sizes) {
    EnvConfig c;
    c.task_id = o.task;
    c.image_size = size;
    const auto t0 = Clock::now();
    Env env(c);
    const double startup = since(t0);
    env.reset(1);
    const double obs_rate = rate(o.seconds, [&] { env.observe(); });
    auto expert = make_expert(o.task);
    env.reset(1);
    expert->reset();
    std::uint64_t seed = 1;
    const double ctrl_rate = rate(o.seconds, [&] {
      if (env.done()) {
        env.reset(++seed);
        expert->reset();
      }
      env.step(expert->act(env.world_state()));
    });
    sizes.push_back({{"image_size", size},
                     {"cameras", 2},
                     {"observations_per_s", obs_rate},
                     {"ms_per_observation", 1000.0 / obs_rate},
                     {"control_steps_per_s_with_render", ctrl_rate},
                     {"env_startup_s", startup}});
  }
  out["render"] = sizes;
  out["goal_observations_per_s_64"] = 300;
  if (o.json) {
    std::printf("%s\n", out.dump(2).c_str());
    return;
  }
  std::printf("task %s, backend %s, llvmpipe threads %s, load average %.2f\n", o.task.c_str(), gl_backend(),
              out["llvmpipe_threads"].get<std::string>().c_str(), load);
  std::printf("physics steps/s              %10.0f\n", out["physics_steps_per_s"].get<double>());
  std::printf("control steps/s (no render)  %10.1f\n", out["control_steps_per_s_no_render"].get<double>());
  for (const auto& s : sizes)
    std::printf("%3dx%-3d  observations/s (2 cams) %8.1f   control steps/s with render %8.1f   startup %.2f s\n",
                s["image_size"].get<int>(), s["image_size"].get<int>(), s["observations_per_s"].get<double>(),
                s["control_steps_per_s_with_render"].get<double>(), s["env_startup_s"].get<double>());
}

void setup(CLI::App& root) {
  auto opts = std::make_shared<Options>();
  auto* cmd = guard_cli::bench_group(root).add_subcommand("sim", "Physics steps/s and rendered observations/s of the tabletop simulator");
  cmd->add_option("--task", opts->task, "Task whose scene is timed");
  cmd->add_option("--sizes", opts->sizes, "Image sizes to time (64, 96, 128), comma-separated")->delimiter(',');
  cmd->add_option("--seconds", opts->seconds, "Seconds per measurement")->check(guard_cli::Positive);
  cmd->add_option("--llvmpipe-threads", opts->llvmpipe_threads, "Set LP_NUM_THREADS (0 = render on the calling thread only)");
  cmd->add_flag("--json", opts->json, "Print JSON instead of a table");
  cmd->callback([opts] { run(*opts); });
}

GUARD_REGISTER_COMMAND(setup);

}  // namespace
