// A read-only snapshot of the tabletop scene computed from the simulator
// state: what the success predicates and the scripted experts look at.
#pragma once

#include <array>
#include <cstddef>

namespace guard::sim {

// A 3-vector in the world frame (metres): x to the right of the front
// camera, y away from it, z up; the table surface is z = 0.
using Vec3 = std::array<double, 3>;

// The movable objects of the scene (free bodies). The first four are the
// cubes that instructions name; the last three are distractors.
enum class Object : int {
  kRedCube = 0,
  kGreenCube,
  kBlueCube,
  kYellowCube,
  kPurpleCylinder,
  kOrangeBox,
  kWhiteBlock,
};
// Number of Object values.
inline constexpr std::size_t kNumObjects = 7;
// Number of distractor objects (the last entries of Object).
inline constexpr std::size_t kNumDistractors = 3;

// The static fixtures, placed at reset.
enum class Fixture : int {
  kPlateLeft = 0,
  kPlateRight,
  kBowl,
  kBasket,
  kTarget,   // flat visual disk for the push task (no collisions)
  kCabinet,  // carries the drawer (slide joint)
  kButton,   // carries the spring-loaded button cap
};
// Number of Fixture values.
inline constexpr std::size_t kNumFixtures = 7;

// Returns the MJCF body name of an object ("red_cube", ...).
const char* object_name(Object o);
// Returns the MJCF body name of a fixture ("plate_left", ...).
const char* fixture_name(Fixture f);

// Pose and contact summary of one movable object.
struct ObjectState {
  bool active = false;     // on the table in this episode (false: parked out of view)
  Vec3 pos{};              // centre of mass
  Vec3 vel{};              // linear velocity
  double yaw = 0;          // rotation about z (rad)
  bool touching_left = false;   // in contact with the left finger
  bool touching_right = false;  // in contact with the right finger
  // True when both fingers touch it (held by the gripper).
  bool grasped() const { return touching_left && touching_right; }
};

// Placement of one fixture (its body origin lies on the table surface).
struct FixtureState {
  bool active = false;  // on the table in this episode
  Vec3 pos{};           // body origin
};

// Everything the predicates and experts read, in world coordinates.
struct WorldState {
  Vec3 tcp_pos{};              // tool centre point between the fingertips
  Vec3 tcp_vel{};              // its velocity
  double gripper_opening = 0;  // distance between the finger inner faces (m), 0..0.1
  double gripper_opening_vel = 0;
  std::array<ObjectState, kNumObjects> objects{};
  std::array<FixtureState, kNumFixtures> fixtures{};
  double drawer_opening = 0;   // slide joint position (m), 0 = closed .. 0.13
  Vec3 drawer_pos{};           // origin of the drawer body (moves with the opening)
  Vec3 handle_pos{};           // centre of the drawer handle
  double button_depth = 0;     // how far the button cap is pressed below its rest (m), >= 0
  double time = 0;             // simulated time (s)

  // The state of one object.
  const ObjectState& obj(Object o) const { return objects[static_cast<std::size_t>(o)]; }
  // The state of one fixture.
  const FixtureState& fix(Fixture f) const { return fixtures[static_cast<std::size_t>(f)]; }
};

}  // namespace guard::sim
