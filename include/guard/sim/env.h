// The tabletop environment: MuJoCo physics of a Cartesian two-finger gripper
// (Meta-World control scheme) and rendered RGB observations from a fixed front
// camera and a wrist camera. Deterministic: the same config, seed and actions
// give bit-identical observations.
//
//   guard::sim::EnvConfig cfg;  cfg.task_id = "pick_place_bowl";
//   guard::sim::Env env(cfg);
//   Observation obs = env.reset(/*seed=*/7);
//   while (!env.done()) obs = env.step(policy(obs));
//   bool ok = env.success();
//
// Not thread-safe; one Env per thread (each owns its model, data and GL context).
#pragma once

#include <array>
#include <cstdint>
#include <memory>
#include <string>
#include <vector>

#include "guard/sim/sim_error.h"
#include "guard/sim/tasks.h"
#include "guard/sim/world_state.h"

namespace guard::sim {

// Normalised action [dx, dy, dz, grip], each in [-1, 1] (clipped). dx..dz move
// the commanded gripper position by at most kActionScale metres per step;
// grip = -1 opens fully, +1 closes fully (finger position targets).
using Action = std::array<float, 4>;

// Metres of commanded gripper motion per control step at |action| = 1.
inline constexpr double kActionScale = 0.015;
// Physics steps (2 ms) per control step: control runs at 20 Hz.
inline constexpr int kSubsteps = 25;
// Length of Observation::robot_state.
inline constexpr int kRobotStateDim = 8;

// Environment configuration. Defaults give the nominal 64x64 setting.
struct EnvConfig {
  std::string task_id = "pick_place_bowl";  // a task of either suite (find_task)
  int image_size = 64;                      // square images: 64, 96 or 128
  bool render = true;                       // false: observations carry no images (physics-only use)
  VariationConfig variation;                // nominal by default
  std::string scene_path;                   // MJCF file; empty = the built-in assets/sim/tabletop.xml
  int max_steps = 0;                        // 0 = the task's own limit

  // Lists every problem (unknown task, image size, variation); empty when valid.
  std::vector<std::string> problems() const;
  // Throws SimError naming every problem.
  void validate() const;
  // JSON object with every field (stored with each demonstration).
  std::string to_json() const;
  // Parses to_json() output; throws SimError naming a bad field.
  static EnvConfig from_json(const std::string& json);
};

// What a policy sees at one step.
struct Observation {
  int height = 0, width = 0;
  std::vector<std::uint8_t> agentview_rgb;    // (H, W, 3) front camera, top row first; empty if !render
  std::vector<std::uint8_t> eye_in_hand_rgb;  // (H, W, 3) wrist camera, top row first; empty if !render
  // (8) tcp position x, y, z (m), gripper opening (m), tcp velocity x, y, z
  // (m/s), gripper opening velocity (m/s).
  std::array<float, kRobotStateDim> robot_state{};
  std::string instruction;  // the episode's instruction (Env::instruction())
};

// Counters of trouble that the control loop survives (reported, never thrown).
struct SimCounters {
  std::int64_t nonfinite_actions = 0;  // action components that were NaN/inf (replaced by 0)
  std::int64_t physics_warnings = 0;   // MuJoCo warnings (contact/constraint overflow, bad qacc: state reset)
};

// One tabletop episode at a time.
class Env {
 public:
  // Loads the scene, checks that it has every body/joint/camera the tasks
  // need and (if cfg.render) creates the offscreen renderer. Throws SimError.
  explicit Env(const EnvConfig& cfg);
  ~Env();
  Env(Env&&) noexcept;
  Env& operator=(Env&&) noexcept;
  Env(const Env&) = delete;
  Env& operator=(const Env&) = delete;

  // Starts an episode: samples the initial state, colours and lights from
  // seed, and returns the first observation.
  Observation reset(std::uint64_t seed);
  // Applies one action (kSubsteps physics steps) and returns the next observation.
  // Stepping after done() is allowed (the episode just continues).
  Observation step(const Action& action);
  // True when the task's success predicate holds in the current state.
  bool success() const;
  // True when success(), wrong_object_at_goal() or the step limit is reached.
  bool done() const;
  // True when the task is exclusive (tabletop-goal) and an object it does not
  // name rests at a goal's place: a failure that ends the episode.
  bool wrong_object_at_goal() const;
  // Control steps taken since reset.
  int steps() const;
  // The step limit of this episode.
  int max_steps() const;
  // The seed of the current episode.
  std::uint64_t seed() const;

  // The task being run.
  const TaskSpec& task() const;
  // Its id.
  const std::string& task_id() const;
  // The current episode's wording of the instruction (one of task().instructions, drawn from the seed).
  const std::string& instruction() const;
  // The configuration.
  const EnvConfig& config() const;
  // The sampled initial state of the current episode.
  const InitialState& initial_state() const;
  // The current state, as the predicates and experts see it.
  WorldState world_state() const;
  // The observation of the current state (renders again).
  Observation observe();
  // Trouble counted since construction.
  SimCounters counters() const;

  // Renders one named camera ("agentview" or "eye_in_hand") at size x size
  // into (size, size, 3) RGB, top row first. Throws when rendering is off.
  std::vector<std::uint8_t> render_camera(const std::string& camera, int size);
  // Projects a world point into a camera image of the given size: returns
  // {row, col, depth}; depth <= 0 means behind the camera.
  std::array<double, 3> project(const std::string& camera, const Vec3& point, int size) const;

  // Raw MuJoCo handles (const mjModel*, const mjData*) for tools and benchmarks.
  const void* raw_model() const;
  const void* raw_data() const;
  // Advances the physics by one mj_step without any control (benchmarks).
  void physics_step();

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

// The built-in scene (assets/sim/tabletop.xml, embedded at build time).
const std::string& builtin_scene_xml();

// OpenGL backend compiled in: "EGL" or "OSMESA".
const char* gl_backend();

// The MuJoCo library's version, e.g. "2.2.2" (from mj_version()).
std::string mujoco_version();

}  // namespace guard::sim
