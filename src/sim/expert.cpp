// Scripted experts: sequences of closed-loop skills (pick-place, push, drawer,
// button). Every skill recomputes its waypoint from the current state at each
// step, so a slipped grasp or a bumped object is retried, not ignored.
#include "guard/sim/expert.h"

#include <cmath>
#include <functional>
#include <memory>
#include <utility>
#include <vector>

namespace guard::sim {
namespace {

constexpr double kGain = 0.8;        // fraction of the remaining error commanded per step
constexpr double kCarryZ = 0.17;     // tcp height while carrying (above every fixture)
constexpr double kOpen = -1, kClose = 1;

double clampd(double v, double lo, double hi) { return std::min(hi, std::max(lo, v)); }
double dist_xy(const Vec3& a, const Vec3& b) { return std::hypot(a[0] - b[0], a[1] - b[1]); }
double dist3(const Vec3& a, const Vec3& b) { return std::hypot(a[0] - b[0], a[1] - b[1], a[2] - b[2]); }

// A proportional step toward target, each axis limited to max_speed (in action units).
Action move_to(const WorldState& ws, const Vec3& target, double grip, double max_speed = 1.0) {
  Action a{};
  for (std::size_t k = 0; k < 3; ++k)
    a[k] = static_cast<float>(clampd(kGain * (target[k] - ws.tcp_pos[k]) / kActionScale, -max_speed, max_speed));
  a[3] = static_cast<float>(grip);
  return a;
}

// One skill of an expert: act() fills the action and returns false once finished.
class Skill {
 public:
  virtual ~Skill() = default;
  virtual bool act(const WorldState& ws, Action* a) = 0;
  virtual std::string name() const = 0;
  std::string phase() const { return phase_names()[static_cast<std::size_t>(phase_)]; }

 protected:
  virtual const std::vector<std::string>& phase_names() const = 0;
  void go(int p) {
    phase_ = p;
    counter_ = 0;
  }
  int phase_ = 0;
  int counter_ = 0;  // steps spent in the current phase
};

// Grasp an object from above, carry it at kCarryZ and release its centre at
// the point place(ws) (recomputed every step).
class PickPlace : public Skill {
 public:
  PickPlace(Object o, std::function<Vec3(const WorldState&)> place) : o_(o), place_(std::move(place)) {}
  std::string name() const override { return std::string("pick_place(") + object_name(o_) + ")"; }

  bool act(const WorldState& ws, Action* a) override {
    const Vec3 obj = ws.obj(o_).pos;
    const Vec3& tcp = ws.tcp_pos;
    ++counter_;
    switch (phase_) {
      case kApproach: {
        // travel at the carry height, come down only once above the object
        const Vec3 t{obj[0], obj[1], dist_xy(tcp, obj) > 0.03 ? kCarryZ : obj[2] + 0.07};
        *a = move_to(ws, t, kOpen);
        if (dist_xy(tcp, t) < 0.008 && std::abs(tcp[2] - t[2]) < 0.02 && ws.gripper_opening > 0.085) go(kDescend);
        return true;
      }
      case kDescend: {
        const Vec3 t{obj[0], obj[1], obj[2]};
        *a = move_to(ws, t, kOpen, 0.7);
        if (dist_xy(tcp, obj) > 0.02) go(kApproach);
        else if (std::abs(tcp[2] - t[2]) < 0.006 && dist_xy(tcp, obj) < 0.01) go(kGrasp);
        return true;
      }
      case kGrasp: {
        *a = move_to(ws, {obj[0], obj[1], obj[2]}, kClose, 0.3);
        if (counter_ >= 6) go(kLift);
        return true;
      }
      case kLift: {
        *a = move_to(ws, {tcp[0], tcp[1], kCarryZ}, kClose);
        if (dist3(tcp, obj) > 0.035) go(kApproach);  // slipped: try again
        else if (tcp[2] > kCarryZ - 0.02) go(kCarry);
        return true;
      }
      case kCarry:
      case kLower: {
        if (dist3(tcp, obj) > 0.035) {
          go(kApproach);
          return true;
        }
        // steer the object's centre, not the tcp, over the place point
        const Vec3 p = place_(ws);
        const Vec3 off{tcp[0] - obj[0], tcp[1] - obj[1], tcp[2] - obj[2]};
        if (phase_ == kCarry) {
          const Vec3 t{p[0] + off[0], p[1] + off[1], kCarryZ};
          *a = move_to(ws, t, kClose);
          if (dist_xy(obj, p) < 0.007) go(kLower);
        } else {
          const Vec3 t{p[0] + off[0], p[1] + off[1], p[2] + off[2]};
          *a = move_to(ws, t, kClose, 0.6);
          if (dist_xy(obj, p) > 0.02) go(kCarry);
          else if (std::abs(obj[2] - p[2]) < 0.005 || counter_ > 30) go(kRelease);
        }
        return true;
      }
      case kRelease: {
        *a = move_to(ws, tcp, kOpen, 0.0);
        if (counter_ >= 5) go(kRetreat);
        return true;
      }
      case kRetreat: {
        const Vec3 t{tcp[0], tcp[1], std::min(kCarryZ, place_(ws)[2] + 0.1)};
        *a = move_to(ws, t, kOpen);
        if (tcp[2] > t[2] - 0.01) go(kDone);
        return true;
      }
      default: return false;
    }
  }

 private:
  enum { kApproach, kDescend, kGrasp, kLift, kCarry, kLower, kRelease, kRetreat, kDone };
  const std::vector<std::string>& phase_names() const override {
    static const std::vector<std::string> n = {"approach", "descend", "grasp", "lift", "carry",
                                               "lower",    "release", "retreat", "done"};
    return n;
  }
  Object o_;
  std::function<Vec3(const WorldState&)> place_;
};

// Push an object across the table until its centre is on the target, with the
// closed fingers behind it; repositions (lifting over it) when it drifts off line.
class Push : public Skill {
 public:
  Push(Object o, Fixture target) : o_(o), target_(target) {}
  bool realign_ = false;
  std::string name() const override { return std::string("push(") + object_name(o_) + ")"; }

  bool act(const WorldState& ws, Action* a) override {
    const Vec3 obj = ws.obj(o_).pos;
    const Vec3 goal = ws.fix(target_).pos;
    const Vec3& tcp = ws.tcp_pos;
    ++counter_;
    const double gx = goal[0] - obj[0], gy = goal[1] - obj[1];
    const double gn = std::max(1e-9, std::hypot(gx, gy));
    const double dx = gx / gn, dy = gy / gn;
    const double kPushZ = 0.018;
    // half-open fingers: two contacts 4 cm apart keep the cube from turning
    const double kPushGrip = kClose;
    const Vec3 behind{obj[0] - 0.045 * dx, obj[1] - 0.045 * dy, kPushZ};
    switch (phase_) {
      case kAbove: {
        const Vec3 t{behind[0], behind[1], 0.075};
        *a = move_to(ws, t, kPushGrip);
        if (dist_xy(tcp, t) < 0.006) go(kDescend);
        return true;
      }
      case kDescend: {
        *a = move_to(ws, behind, kPushGrip, 0.6);
        if (dist_xy(tcp, behind) > 0.015) go(kAbove);
        else if (std::abs(tcp[2] - kPushZ) < 0.006) go(kPush);
        return true;
      }
      case kPush: {
        if (gn < 0.008) {
          *a = move_to(ws, tcp, kPushGrip, 0.0);
          return true;
        }
        const double rx = tcp[0] - obj[0], ry = tcp[1] - obj[1];
        const double along = rx * dx + ry * dy;  // negative: behind the object
        const double lateral = -rx * dy + ry * dx;
        if (along > -0.02 || std::abs(lateral) > 0.03) {  // beside or ahead of it: go round over the top
          go(kLift);
          return act(ws, a);
        }
        // off line: slide sideways behind it, staying low (hysteresis 4-14 mm)
        if (std::abs(lateral) > 0.014) realign_ = true;
        if (std::abs(lateral) < 0.004) realign_ = false;
        if (realign_) {
          *a = move_to(ws, behind, kPushGrip, 0.4);
          return true;
        }
        // drive toward a point beyond the centre on the object-goal line
        const double ahead = std::min(0.03, gn);
        const Vec3 t{obj[0] + ahead * dx, obj[1] + ahead * dy, kPushZ};
        *a = move_to(ws, t, kPushGrip, 0.4);
        return true;
      }
      case kLift: {
        *a = move_to(ws, {tcp[0] - 0.02 * dx, tcp[1] - 0.02 * dy, 0.075}, kPushGrip);
        if (tcp[2] > 0.065) go(kAbove);
        return true;
      }
      default: return false;
    }
  }

 private:
  enum { kAbove, kDescend, kPush, kLift };
  const std::vector<std::string>& phase_names() const override {
    static const std::vector<std::string> n = {"above", "descend", "push", "lift"};
    return n;
  }
  Object o_;
  Fixture target_;
};

// Grasp the drawer handle from above and pull it out.
class OpenDrawer : public Skill {
 public:
  explicit OpenDrawer(double until) : until_(until) {}
  std::string name() const override { return "open_drawer"; }

  bool act(const WorldState& ws, Action* a) override {
    const Vec3& h = ws.handle_pos;
    const Vec3 g{h[0], h[1] - 0.008, h[2]};
    const Vec3& tcp = ws.tcp_pos;
    ++counter_;
    switch (phase_) {
      case kAbove: {
        const Vec3 t{g[0], g[1], g[2] + 0.08};
        *a = move_to(ws, t, kOpen);
        if (dist_xy(tcp, t) < 0.006 && std::abs(tcp[2] - t[2]) < 0.02 && ws.gripper_opening > 0.085) go(kDescend);
        return true;
      }
      case kDescend: {
        *a = move_to(ws, g, kOpen, 0.6);
        if (dist_xy(tcp, g) > 0.015) go(kAbove);
        else if (std::abs(tcp[2] - g[2]) < 0.006) go(kGrasp);
        return true;
      }
      case kGrasp: {
        *a = move_to(ws, g, kClose, 0.3);
        if (counter_ >= 6) go(kPull);
        return true;
      }
      case kPull: {
        *a = move_to(ws, {g[0], g[1] - 0.05, g[2]}, kClose, 0.6);
        if (dist3(tcp, g) > 0.03) go(kRelease);  // lost the handle: let go and retry
        else if (ws.drawer_opening >= until_) go(kRelease);
        return true;
      }
      case kRelease: {
        *a = move_to(ws, tcp, kOpen, 0.0);
        if (counter_ >= 5) go(ws.drawer_opening >= until_ ? kRetreat : kAbove);
        return true;
      }
      case kRetreat: {
        const Vec3 t{tcp[0], tcp[1] - 0.01, g[2] + 0.1};
        *a = move_to(ws, t, kOpen);
        if (tcp[2] > t[2] - 0.01) go(kDone);
        return true;
      }
      default: return false;
    }
  }

 private:
  enum { kAbove, kDescend, kGrasp, kPull, kRelease, kRetreat, kDone };
  const std::vector<std::string>& phase_names() const override {
    static const std::vector<std::string> n = {"above", "descend", "grasp", "pull", "release", "retreat", "done"};
    return n;
  }
  double until_;
};

// Push the drawer shut with the closed fingers against the handle's front.
class CloseDrawer : public Skill {
 public:
  std::string name() const override { return "close_drawer"; }

  bool act(const WorldState& ws, Action* a) override {
    const Vec3& h = ws.handle_pos;
    const Vec3& tcp = ws.tcp_pos;
    const Vec3 start{h[0], h[1] - 0.055, h[2]};
    ++counter_;
    switch (phase_) {
      case kAbove: {
        const Vec3 t{start[0], start[1], start[2] + 0.07};
        *a = move_to(ws, t, kClose);
        if (dist_xy(tcp, t) < 0.008) go(kDescend);
        return true;
      }
      case kDescend: {
        *a = move_to(ws, start, kClose, 0.6);
        if (std::abs(tcp[2] - start[2]) < 0.006) go(kPush);
        return true;
      }
      case kPush: {
        *a = move_to(ws, {h[0], h[1] + 0.04, h[2]}, kClose, 0.6);
        if (std::abs(tcp[0] - h[0]) > 0.02 || std::abs(tcp[2] - h[2]) > 0.02) go(kAbove);
        return true;
      }
      default: return false;
    }
  }

 private:
  enum { kAbove, kDescend, kPush };
  const std::vector<std::string>& phase_names() const override {
    static const std::vector<std::string> n = {"above", "descend", "push"};
    return n;
  }
};

// Press the button cap down with the closed fingertips.
class PressButton : public Skill {
 public:
  std::string name() const override { return "press_button"; }

  bool act(const WorldState& ws, Action* a) override {
    const Vec3& b = ws.fix(Fixture::kButton).pos;
    const Vec3& tcp = ws.tcp_pos;
    ++counter_;
    switch (phase_) {
      case kAbove: {
        const Vec3 t{b[0], b[1], b[2] + 0.12};
        *a = move_to(ws, t, kClose);
        if (dist_xy(tcp, t) < 0.006) go(kPress);
        return true;
      }
      case kPress: {
        *a = move_to(ws, {b[0], b[1], b[2] + 0.045}, kClose, 0.6);
        if (dist_xy(tcp, b) > 0.015) go(kAbove);
        return true;
      }
      default: return false;
    }
  }

 private:
  enum { kAbove, kPress };
  const std::vector<std::string>& phase_names() const override {
    static const std::vector<std::string> n = {"above", "press"};
    return n;
  }
};

// place points for pick-place (object centre at release)
Vec3 above_fixture(const WorldState& ws, Fixture f, double dx, double surface) {
  const Vec3& p = ws.fix(f).pos;
  return {p[0] + dx, p[1], p[2] + surface + 0.02 + 0.008};
}

class SequenceExpert : public Expert {
 public:
  using Factory = std::function<std::vector<std::unique_ptr<Skill>>()>;
  explicit SequenceExpert(Factory f) : factory_(std::move(f)) { reset(); }
  void reset() override {
    skills_ = factory_();
    current_ = 0;
  }
  Action act(const WorldState& ws) override {
    Action a{};
    while (current_ < skills_.size()) {
      if (skills_[current_]->act(ws, &a)) return a;
      ++current_;
    }
    return move_to(ws, ws.tcp_pos, kOpen, 0.0);  // all skills done: hold still
  }
  std::string phase() const override {
    if (current_ >= skills_.size()) return "done";
    return skills_[current_]->name() + ":" + skills_[current_]->phase();
  }

 private:
  Factory factory_;
  std::vector<std::unique_ptr<Skill>> skills_;
  std::size_t current_ = 0;
};

std::unique_ptr<PickPlace> pick_place_onto(Object o, Fixture f, double dx, double surface) {
  return std::make_unique<PickPlace>(o, [=](const WorldState& ws) { return above_fixture(ws, f, dx, surface); });
}

// The skill that reaches one sub-goal.
std::unique_ptr<Skill> skill_for(const Subgoal& g) {
  constexpr double kPlateTop = 0.008, kBowlTop = 0.008, kBasketTop = 0.006;
  switch (g.kind) {
    case Subgoal::Kind::kInBowl: return pick_place_onto(g.object, Fixture::kBowl, g.place_dx, kBowlTop);
    case Subgoal::Kind::kOnPlate: return pick_place_onto(g.object, g.fixture, g.place_dx, kPlateTop);
    case Subgoal::Kind::kInBasket: return pick_place_onto(g.object, Fixture::kBasket, g.place_dx, kBasketTop);
    case Subgoal::Kind::kOnTarget: return std::make_unique<Push>(g.object, Fixture::kTarget);
    case Subgoal::Kind::kStackedOn: {
      const Object base = g.base;
      return std::make_unique<PickPlace>(g.object, [base](const WorldState& ws) {
        const Vec3& b = ws.obj(base).pos;
        return Vec3{b[0], b[1], b[2] + 0.04 + 0.006};
      });
    }
    case Subgoal::Kind::kInDrawer:
      return std::make_unique<PickPlace>(g.object, [](const WorldState& ws) {
        const Vec3& d = ws.drawer_pos;
        return Vec3{d[0], d[1] - 0.01, d[2] + 0.02 + 0.02 + 0.008};
      });
    case Subgoal::Kind::kDrawerOpen:
    case Subgoal::Kind::kDrawerOpenForCube: return std::make_unique<OpenDrawer>(0.125);
    case Subgoal::Kind::kDrawerClosed: return std::make_unique<CloseDrawer>();
    case Subgoal::Kind::kButtonPressed: return std::make_unique<PressButton>();
  }
  throw SimError("no scripted skill for this sub-goal kind");
}

}  // namespace

std::unique_ptr<Expert> make_expert(const std::string& task_id) {
  const TaskSpec& task = find_task(task_id);  // throws for unknown ids
  if (task.goals.empty()) throw SimError("task '" + task_id + "': no scripted expert");
  const std::vector<Subgoal> goals = task.goals;
  // one skill per sub-goal, in order
  return std::make_unique<SequenceExpert>([goals] {
    std::vector<std::unique_ptr<Skill>> v;
    for (const Subgoal& g : goals) v.push_back(skill_for(g));
    return v;
  });
}

namespace {
// The expert from the current state to done(), recording its steps into ep.
void run_expert_from(Env& env, Expert& expert, Observation obs, bool record, ExpertEpisode& ep) {
  while (!env.done()) {
    const WorldState ws = env.world_state();
    const Action a = expert.act(ws);
    if (record) {
      ep.observations.push_back(std::move(obs));
      ep.actions.push_back(a);
      ep.grounding.push_back(grounding_labels(env.task(), ws));
    }
    obs = env.step(a);
  }
  ep.success = env.success();
  ep.steps = env.steps();
}
}  // namespace

ExpertEpisode run_expert_episode(Env& env, Expert& expert, std::uint64_t seed, bool record) {
  ExpertEpisode ep;
  Observation obs = env.reset(seed);
  expert.reset();
  run_expert_from(env, expert, std::move(obs), record, ep);
  return ep;
}

ExpertEpisode run_takeover_episode(Env& env, Expert& expert, std::uint64_t seed, const EpisodeLead& lead) {
  ExpertEpisode ep;
  Observation obs = env.reset(seed);
  expert.reset();
  while (!env.done()) {
    const std::vector<Action> actions = lead(obs, env.steps(), seed);
    if (actions.empty()) break;
    for (const Action& a : actions) {
      if (env.done()) break;
      (void)expert.act(env.world_state());  // the expert follows the state; the lead's action executes
      obs = env.step(a);
      ++ep.handover;
    }
  }
  if (env.done()) {
    ep.lead_ended = true;
    ep.steps = env.steps();
    return ep;
  }
  run_expert_from(env, expert, std::move(obs), /*record=*/true, ep);
  return ep;
}

}  // namespace guard::sim
