// The ten tabletop tasks: placements, sampling and success predicates.
#include "guard/sim/tasks.h"

#include <nlohmann/json.hpp>

#include <cmath>
#include <set>
#include <sstream>

#include "guard/sim/sim_error.h"
#include "sim/rng.h"

namespace guard::sim {

// ------------------------------------------------------------------ names

const char* object_name(Object o) {
  static const char* names[kNumObjects] = {"red_cube",        "green_cube", "blue_cube",  "yellow_cube",
                                           "purple_cylinder", "orange_box", "white_block"};
  return names[static_cast<int>(o)];
}

const char* fixture_name(Fixture f) {
  static const char* names[kNumFixtures] = {"plate_left", "plate_right", "bowl", "basket",
                                            "target",     "cabinet",     "button_base"};
  return names[static_cast<int>(f)];
}

// ------------------------------------------------------------------ variation

VariationConfig VariationConfig::nominal() { return VariationConfig{}; }

VariationConfig VariationConfig::evaluation() {
  VariationConfig v;
  v.position_range_scale = 1.25;
  v.n_distractors = 1;
  // Actuation noise, as in harder(): without it successes are so short that they end
  // inside GUARD's calibration window and the conformal band has no calibration curves.
  v.action_noise = 0.1;
  return v;
}

VariationConfig VariationConfig::harder() {
  VariationConfig v;
  v.position_range_scale = 1.5;
  v.n_distractors = 2;
  v.color_jitter = 0.12;
  v.light_jitter = 0.35;
  // Actuation noise on every executed action component. Without it the
  // policy's successes are so short (close_drawer in ~5 chunk steps) that they
  // end inside GUARD's calibration window (chunk steps 3-8) and the conformal
  // band has no calibration curves; see docs/sim.md.
  v.action_noise = 0.1;
  v.ee_start_jitter = 0.04;
  return v;
}

std::vector<std::string> VariationConfig::problems() const {
  std::vector<std::string> out;
  auto bad = [&](bool cond, const std::string& what) {
    if (cond) out.push_back(what);
  };
  std::ostringstream os;
  bad(!(position_range_scale >= 0 && position_range_scale <= 4),
      "variation.position_range_scale must be in [0, 4], got " + std::to_string(position_range_scale));
  bad(n_distractors < 0 || n_distractors > static_cast<int>(kNumDistractors),
      "variation.n_distractors must be in [0, 3], got " + std::to_string(n_distractors));
  bad(!(color_jitter >= 0 && color_jitter <= 0.5),
      "variation.color_jitter must be in [0, 0.5], got " + std::to_string(color_jitter));
  bad(!(light_jitter >= 0 && light_jitter <= 0.9),
      "variation.light_jitter must be in [0, 0.9], got " + std::to_string(light_jitter));
  bad(!(action_noise >= 0 && action_noise <= 2), "variation.action_noise must be in [0, 2], got " + std::to_string(action_noise));
  bad(!(action_push >= 0 && action_push <= 1), "variation.action_push must be in [0, 1], got " + std::to_string(action_push));
  bad(!(ee_start_jitter >= 0 && ee_start_jitter <= 0.1),
      "variation.ee_start_jitter must be in [0, 0.1], got " + std::to_string(ee_start_jitter));
  return out;
}

void VariationConfig::validate() const {
  const auto p = problems();
  if (p.empty()) return;
  std::string msg = "invalid variation config: ";
  for (std::size_t i = 0; i < p.size(); ++i) msg += (i ? "; " : "") + p[i];
  throw SimError(msg);
}

std::string VariationConfig::to_json() const {
  nlohmann::json j = {{"position_range_scale", position_range_scale}, {"n_distractors", n_distractors},
                      {"color_jitter", color_jitter},                 {"light_jitter", light_jitter},
                      {"action_noise", action_noise},                 {"ee_start_jitter", ee_start_jitter}};
  // written only when used, so files recorded before the field existed resume unchanged
  if (action_push != 0) j["action_push"] = action_push;
  return j.dump();
}

VariationConfig VariationConfig::from_json(const std::string& text) {
  nlohmann::json j;
  try {
    j = nlohmann::json::parse(text);
  } catch (const std::exception& e) {
    throw SimError(std::string("variation config: expected a JSON object: ") + e.what());
  }
  if (!j.is_object()) throw SimError("variation config: expected a JSON object");
  VariationConfig v;
  for (auto it = j.begin(); it != j.end(); ++it) {
    const std::string& k = it.key();
    auto num = [&](double* field) {
      if (!it->is_number()) throw SimError("variation config: field '" + k + "' must be a number");
      *field = it->get<double>();
    };
    if (k == "position_range_scale") num(&v.position_range_scale);
    else if (k == "color_jitter") num(&v.color_jitter);
    else if (k == "light_jitter") num(&v.light_jitter);
    else if (k == "action_noise") num(&v.action_noise);
    else if (k == "ee_start_jitter") num(&v.ee_start_jitter);
    else if (k == "action_push") num(&v.action_push);
    else if (k == "n_distractors") {
      if (!it->is_number_integer()) throw SimError("variation config: field 'n_distractors' must be an integer");
      v.n_distractors = it->get<int>();
    } else {
      throw SimError("variation config: unknown field '" + k + "'");
    }
  }
  return v;
}

bool VariationConfig::operator==(const VariationConfig& o) const {
  return position_range_scale == o.position_range_scale && n_distractors == o.n_distractors &&
         color_jitter == o.color_jitter && light_jitter == o.light_jitter && action_noise == o.action_noise &&
         ee_start_jitter == o.ee_start_jitter && action_push == o.action_push;
}

// ------------------------------------------------------------------ predicates

namespace {

using thresholds::kBasketHalf;

double dxy(const Vec3& a, const Vec3& b) { return std::hypot(a[0] - b[0], a[1] - b[1]); }

bool on_plate(const WorldState& ws, Object o, Fixture plate) {
  const auto& s = ws.obj(o);
  const auto& p = ws.fix(plate);
  return s.active && p.active && dxy(s.pos, p.pos) < thresholds::kPlateRadius &&
         s.pos[2] - p.pos[2] < thresholds::kPlateMaxHeight && !s.grasped();
}

bool in_bowl(const WorldState& ws, Object o) {
  const auto& s = ws.obj(o);
  const auto& b = ws.fix(Fixture::kBowl);
  return s.active && b.active && dxy(s.pos, b.pos) < thresholds::kBowlRadius &&
         s.pos[2] - b.pos[2] < thresholds::kBowlMaxHeight && !s.grasped();
}

bool in_basket(const WorldState& ws, Object o) {
  const auto& s = ws.obj(o);
  const auto& b = ws.fix(Fixture::kBasket);
  return s.active && b.active && std::abs(s.pos[0] - b.pos[0]) < kBasketHalf &&
         std::abs(s.pos[1] - b.pos[1]) < kBasketHalf && s.pos[2] - b.pos[2] < thresholds::kBasketMaxHeight &&
         !s.grasped();
}

bool pushed_to_target(const WorldState& ws, Object o) {
  const auto& s = ws.obj(o);
  const auto& t = ws.fix(Fixture::kTarget);
  return s.active && t.active && dxy(s.pos, t.pos) < thresholds::kPushRadius;
}

bool stacked(const WorldState& ws, Object top, Object bottom) {
  const auto& a = ws.obj(top);
  const auto& b = ws.obj(bottom);
  const double dz = a.pos[2] - b.pos[2];
  return a.active && b.active && dxy(a.pos, b.pos) < thresholds::kStackXY && dz > thresholds::kStackDzLo &&
         dz < thresholds::kStackDzHi && !a.grasped();
}

bool in_drawer(const WorldState& ws, Object o) {
  const auto& s = ws.obj(o);
  if (!s.active || !ws.fix(Fixture::kCabinet).active) return false;
  const double lx = s.pos[0] - ws.drawer_pos[0], ly = s.pos[1] - ws.drawer_pos[1], lz = s.pos[2] - ws.drawer_pos[2];
  return ws.drawer_opening >= thresholds::kDrawerOpenForCube && std::abs(lx) < 0.075 && ly > -0.068 &&
         ly < 0.063 && lz < 0.07 && !s.grasped();
}

Subgoal put(Subgoal::Kind k, Object o, double place_dx = 0) {
  Subgoal g;
  g.kind = k;
  g.object = o;
  g.place_dx = place_dx;
  return g;
}
Subgoal on_plate_goal(Object o, Fixture plate) {
  Subgoal g = put(Subgoal::Kind::kOnPlate, o);
  g.fixture = plate;
  return g;
}
Subgoal stack_goal(Object top, Object bottom) {
  Subgoal g = put(Subgoal::Kind::kStackedOn, top);
  g.base = bottom;
  return g;
}
Subgoal state_goal(Subgoal::Kind k) {
  Subgoal g;
  g.kind = k;
  return g;
}

Placement obj(Object o, Range x, Range y, Range yaw = {-0.3, 0.3}) {
  return Placement{false, static_cast<int>(o), x, y, yaw};
}
Placement fix(Fixture f, Range x, Range y) { return Placement{true, static_cast<int>(f), x, y, {0, 0}}; }
// A cube the instruction names: its own square region of half-width kCubeRegion around (cx, cy), as
// LIBERO gives every object its own small initialisation region. (Until 2026-12 the named cubes of a
// task shared one region up to 27 cm wide, so the policy had to find a cube anywhere on half the table
// and place it to 2-5 cm; a policy trained here from scratch in 45 minutes could not, see docs/sim.md.)
constexpr double kCubeRegion = 0.04;
Placement cube(Object o, double cx, double cy) {
  return obj(o, {cx - kCubeRegion, cx + kCubeRegion}, {cy - kCubeRegion, cy + kCubeRegion});
}

// the task table
std::vector<TaskSpec> build_tasks() {
  std::vector<TaskSpec> t;
  const Range plate_l_x{-0.2, -0.12}, plate_r_x{0.12, 0.2}, plate_y{0.02, 0.14};
  const Range cab_x{-0.12, 0.0}, cab_y{0.15, 0.18};
  {
    TaskSpec s;
    s.id = "pick_place_bowl";
    s.instruction = "put the red cube in the bowl";
    s.skill = "pick_place";
    s.max_steps = 160;
    s.placements = {fix(Fixture::kBowl, {0.08, 0.2}, {-0.04, 0.14}), cube(Object::kRedCube, -0.12, -0.07),
                    cube(Object::kGreenCube, -0.12, 0.11)};
    s.success_rule = "red cube centre within 0.05 m (xy) of the bowl centre, below 0.05 m, not held";
    s.goals = {put(Subgoal::Kind::kInBowl, Object::kRedCube)};
    t.push_back(s);
  }
  {
    TaskSpec s;
    s.id = "pick_place_plate";
    s.instruction = "put the green cube on the right plate";
    s.skill = "pick_place";
    s.max_steps = 160;
    s.placements = {fix(Fixture::kPlateLeft, plate_l_x, plate_y), fix(Fixture::kPlateRight, plate_r_x, plate_y),
                    cube(Object::kGreenCube, 0.09, -0.1), cube(Object::kRedCube, -0.09, -0.1)};
    s.success_rule = "green cube centre within 0.055 m (xy) of the right plate centre, below 0.045 m, not held";
    s.goals = {on_plate_goal(Object::kGreenCube, Fixture::kPlateRight)};
    t.push_back(s);
  }
  {
    TaskSpec s;
    s.id = "push_to_target";
    s.instruction = "push the blue cube onto the green target";
    s.skill = "push";
    s.max_steps = 160;
    s.placements = {cube(Object::kBlueCube, 0.0, -0.08), fix(Fixture::kTarget, {-0.04, 0.04}, {0.06, 0.14}),
                    obj(Object::kYellowCube, {0.2, 0.27}, {-0.15, 0.15})};
    s.success_rule = "blue cube centre within 0.03 m (xy) of the target centre";
    s.goals = {put(Subgoal::Kind::kOnTarget, Object::kBlueCube)};
    t.push_back(s);
  }
  {
    TaskSpec s;
    s.id = "open_drawer";
    s.instruction = "open the drawer";
    s.skill = "open_drawer";
    s.max_steps = 120;
    s.placements = {fix(Fixture::kCabinet, cab_x, cab_y), obj(Object::kBlueCube, {0.12, 0.25}, {-0.15, 0.05})};
    s.drawer_opening = {0, 0};
    s.success_rule = "drawer opening >= 0.10 m";
    s.goals = {state_goal(Subgoal::Kind::kDrawerOpen)};
    t.push_back(s);
  }
  {
    TaskSpec s;
    s.id = "close_drawer";
    s.instruction = "close the drawer";
    s.skill = "close_drawer";
    s.max_steps = 120;
    s.placements = {fix(Fixture::kCabinet, cab_x, cab_y), obj(Object::kBlueCube, {0.12, 0.25}, {-0.15, 0.05})};
    s.drawer_opening = {0.09, 0.12};
    s.success_rule = "drawer opening <= 0.01 m";
    s.goals = {state_goal(Subgoal::Kind::kDrawerClosed)};
    t.push_back(s);
  }
  {
    TaskSpec s;
    s.id = "press_button";
    s.instruction = "press the button";
    s.skill = "press_button";
    s.max_steps = 100;
    s.placements = {fix(Fixture::kButton, {-0.15, 0.15}, {-0.05, 0.12}), obj(Object::kRedCube, {-0.22, 0.22}, {-0.15, 0.15})};
    s.success_rule = "button cap pressed >= 0.008 m below its rest position";
    s.goals = {state_goal(Subgoal::Kind::kButtonPressed)};
    t.push_back(s);
  }
  {
    TaskSpec s;
    s.id = "stack_cubes";
    s.instruction = "stack the red cube on the blue cube";
    s.skill = "stack";
    s.max_steps = 160;
    s.placements = {cube(Object::kBlueCube, 0.08, -0.03), cube(Object::kRedCube, -0.1, -0.03),
                    obj(Object::kYellowCube, {-0.06, 0.06}, {0.12, 0.18})};
    s.success_rule = "red cube centre within 0.02 m (xy) of the blue cube centre and 0.03-0.05 m above it, not held";
    s.goals = {stack_goal(Object::kRedCube, Object::kBlueCube)};
    t.push_back(s);
  }
  {
    TaskSpec s;
    s.id = "basket_two_cubes";
    s.instruction = "put both the red cube and the yellow cube in the basket";
    s.skill = "two_step";
    s.n_subgoals = 2;
    s.max_steps = 300;
    s.placements = {fix(Fixture::kBasket, {0.1, 0.18}, {0.0, 0.12}), cube(Object::kRedCube, -0.17, -0.08),
                    cube(Object::kYellowCube, -0.17, 0.1), obj(Object::kGreenCube, {-0.06, 0.02}, {-0.2, -0.12})};
    s.success_rule = "each of the red and yellow cube centres within 0.07 m (|dx|, |dy|) of the basket centre, below 0.06 m, not held";
    s.goals = {put(Subgoal::Kind::kInBasket, Object::kRedCube, -0.035), put(Subgoal::Kind::kInBasket, Object::kYellowCube, 0.035)};
    t.push_back(s);
  }
  {
    TaskSpec s;
    s.id = "drawer_put_cube";
    s.instruction = "open the drawer and put the blue cube in it";
    s.skill = "two_step";
    s.n_subgoals = 2;
    s.max_steps = 300;
    s.placements = {fix(Fixture::kCabinet, {-0.1, -0.02}, cab_y), cube(Object::kBlueCube, 0.17, -0.1),
                    obj(Object::kRedCube, {-0.27, -0.19}, {-0.2, -0.12})};
    s.drawer_opening = {0, 0};
    s.success_rule = "drawer opening >= 0.08 m and the blue cube inside the drawer tray, not held";
    s.goals = {state_goal(Subgoal::Kind::kDrawerOpenForCube), put(Subgoal::Kind::kInDrawer, Object::kBlueCube)};
    t.push_back(s);
  }
  {
    TaskSpec s;
    s.id = "two_plates";
    s.instruction = "put the red cube on the left plate and the green cube on the right plate";
    s.skill = "two_step";
    s.n_subgoals = 2;
    s.max_steps = 300;
    s.placements = {fix(Fixture::kPlateLeft, plate_l_x, plate_y), fix(Fixture::kPlateRight, plate_r_x, plate_y),
                    cube(Object::kRedCube, -0.09, -0.1), cube(Object::kGreenCube, 0.09, -0.1)};
    s.success_rule = "red cube on the left plate and green cube on the right plate (plate rule: within 0.055 m xy, below 0.045 m, not held)";
    s.goals = {on_plate_goal(Object::kRedCube, Fixture::kPlateLeft), on_plate_goal(Object::kGreenCube, Fixture::kPlateRight)};
    t.push_back(s);
  }
  for (auto& s : t) {
    s.instructions = {s.instruction};
    s.family = s.id;
  }
  return t;
}

// ------------------------------------------------------------ tabletop-goal
//
// Three scene families. In each, every task samples the same scene (the same
// fixtures, the four cubes shuffled over the same four slots), so only the
// instruction says which cube to move and where:
//   containers: left plate, bowl, right plate at the back; four cubes in a front row.
//   table:      push target (back left), basket (back right); four cubes in a front row.
//   cabinet:    the cabinet with its drawer half open (back left), the button
//               (right); four cubes in a 2 x 2 block front right.

constexpr Object kCubes[4] = {Object::kRedCube, Object::kGreenCube, Object::kBlueCube, Object::kYellowCube};

std::string colour(Object o) {
  const std::string n = object_name(o);
  return n.substr(0, n.find('_'));
}

Placement slot(double cx, double cy, double hx, double hy) { return obj(Object::kRedCube, {cx - hx, cx + hx}, {cy - hy, cy + hy}); }

struct Family {
  std::string name;
  std::vector<Placement> placements, slots;
  Range drawer_opening;
};

Family containers_family() {
  Family f{"containers", {}, {}, {0, 0}};
  f.placements = {fix(Fixture::kPlateLeft, {-0.21, -0.17}, {0.1, 0.14}), fix(Fixture::kBowl, {-0.02, 0.02}, {0.11, 0.15}),
                  fix(Fixture::kPlateRight, {0.17, 0.21}, {0.1, 0.14})};
  for (double x : {-0.195, -0.065, 0.065, 0.195}) f.slots.push_back(slot(x, -0.07, 0.015, 0.025));
  return f;
}

Family table_family() {
  Family f{"table", {}, {}, {0, 0}};
  f.placements = {fix(Fixture::kTarget, {-0.14, -0.1}, {0.1, 0.14}), fix(Fixture::kBasket, {0.13, 0.17}, {0.12, 0.16})};
  for (double x : {-0.195, -0.065, 0.065, 0.195}) f.slots.push_back(slot(x, -0.09, 0.015, 0.02));
  return f;
}

Family cabinet_family() {
  Family f{"cabinet", {}, {}, {0.04, 0.06}};
  f.placements = {fix(Fixture::kCabinet, {-0.15, -0.11}, {0.155, 0.175}), fix(Fixture::kButton, {0.15, 0.19}, {0.1, 0.14})};
  for (double x : {0.075, 0.205})
    for (double y : {-0.16, -0.03}) f.slots.push_back(slot(x, y, 0.01, 0.01));
  return f;
}

// Where an object sub-goal sends its object, in the instruction's words.
struct Goal {
  Subgoal::Kind kind;
  Fixture plate;
  std::string id, train_words, reworded_words;  // id part, "in the bowl", "into the bowl"
};

const std::vector<Goal>& place_goals() {
  static const std::vector<Goal> g = {
      {Subgoal::Kind::kInBowl, Fixture::kBowl, "bowl", "in the bowl", "into the bowl"},
      {Subgoal::Kind::kOnPlate, Fixture::kPlateLeft, "left_plate", "on the left plate", "onto the left plate"},
      {Subgoal::Kind::kOnPlate, Fixture::kPlateRight, "right_plate", "on the right plate", "onto the right plate"},
  };
  return g;
}

std::string rule_of(const Subgoal& g) {
  const std::string o = object_name(g.object);
  switch (g.kind) {
    case Subgoal::Kind::kInBowl: return o + " centre within 0.05 m (xy) of the bowl centre, below 0.05 m, not held";
    case Subgoal::Kind::kOnPlate:
      return o + " centre within 0.055 m (xy) of the " + fixture_name(g.fixture) + " centre, below 0.045 m, not held";
    case Subgoal::Kind::kInBasket: return o + " centre within 0.07 m (|dx|, |dy|) of the basket centre, below 0.06 m, not held";
    case Subgoal::Kind::kOnTarget: return o + " centre within 0.03 m (xy) of the target centre";
    case Subgoal::Kind::kStackedOn:
      return o + " centre within 0.02 m (xy) of the " + object_name(g.base) + " centre and 0.03-0.05 m above it, not held";
    case Subgoal::Kind::kInDrawer: return o + " inside the drawer tray with the drawer open >= 0.08 m, not held";
    case Subgoal::Kind::kDrawerOpen: return "drawer opening >= 0.10 m";
    case Subgoal::Kind::kDrawerOpenForCube: return "drawer opening >= 0.08 m";
    case Subgoal::Kind::kDrawerClosed: return "drawer opening <= 0.01 m";
    case Subgoal::Kind::kButtonPressed: return "button cap pressed >= 0.008 m below its rest position";
  }
  return "";
}

std::vector<TaskSpec> build_goal_tasks() {
  std::vector<TaskSpec> t;
  auto add = [&](const Family& f, std::string id, std::string skill, int max_steps, std::vector<Subgoal> goals,
                 std::vector<std::string> train_words, std::vector<std::string> reworded, bool held_out, bool reword) {
    TaskSpec s;
    s.suite = "tabletop-goal";
    s.family = f.name;
    s.id = "goal_" + id;
    s.skill = std::move(skill);
    s.max_steps = max_steps;
    s.goals = std::move(goals);
    s.n_subgoals = static_cast<int>(s.goals.size());
    s.placements = f.placements;
    s.slots = f.slots;
    s.slot_objects.assign(std::begin(kCubes), std::end(kCubes));
    s.drawer_opening = f.drawer_opening;
    s.exclusive = true;
    s.instructions = train_words;
    s.split = held_out ? "held_out_composition" : "train";
    for (const auto& g : s.goals) s.success_rule += (s.success_rule.empty() ? "" : "; then ") + rule_of(g);
    s.success_rule += "; no other object at a goal's place (ends the episode)";
    if (held_out) {  // a new pairing: every wording, the reworded ones too
      s.instructions.insert(s.instructions.end(), reworded.begin(), reworded.end());
    }
    s.instruction = s.instructions.front();
    t.push_back(s);
    if (reword) {  // the same composition said only in words no training task uses
      s.id += "_reworded";
      s.split = "held_out_wording";
      s.instructions = reworded;
      s.instruction = s.instructions.front();
      t.push_back(s);
    }
  };
  const Family cont = containers_family(), table = table_family(), cab = cabinet_family();
  // containers: pick-place, 4 colours x 3 places; three pairs held out
  for (Object c : kCubes)
    for (const Goal& g : place_goals()) {
      const std::string cc = colour(c);
      const bool held = (c == Object::kYellowCube && g.id == "bowl") || (c == Object::kGreenCube && g.id == "right_plate") ||
                        (c == Object::kBlueCube && g.id == "left_plate");
      const bool reword = c == Object::kRedCube && g.id == "bowl";
      Subgoal sg = put(g.kind, c);
      sg.fixture = g.plate;
      add(cont, "put_" + cc + "_" + g.id, "pick_place", 160, {sg},
          {"put the " + cc + " cube " + g.train_words, "place the " + cc + " cube " + g.train_words,
           "pick up the " + cc + " cube and put it " + g.train_words},
          {"move the " + cc + " cube " + g.reworded_words, "drop the " + cc + " cube " + g.reworded_words}, held, reword);
    }
  // containers: two cubes onto the two plates, six ordered pairs; one held out
  const std::pair<Object, Object> plate_pairs[] = {{Object::kRedCube, Object::kGreenCube},   {Object::kGreenCube, Object::kRedCube},
                                                   {Object::kBlueCube, Object::kYellowCube}, {Object::kYellowCube, Object::kBlueCube},
                                                   {Object::kRedCube, Object::kBlueCube},    {Object::kGreenCube, Object::kYellowCube}};
  for (const auto& [a, b] : plate_pairs) {
    const std::string ca = colour(a), cb = colour(b);
    const bool held = a == Object::kGreenCube && b == Object::kYellowCube;
    const bool reword = a == Object::kRedCube && b == Object::kGreenCube;
    add(cont, "plates_" + ca + "_" + cb, "two_step", 300,
        {on_plate_goal(a, Fixture::kPlateLeft), on_plate_goal(b, Fixture::kPlateRight)},
        {"put the " + ca + " cube on the left plate and the " + cb + " cube on the right plate",
         "place the " + ca + " cube on the left plate and then the " + cb + " cube on the right plate"},
        {"move the " + ca + " cube onto the left plate and the " + cb + " cube onto the right plate"}, held, reword);
  }
  // table: push each colour onto the target (yellow held out), each into the basket (red held out)
  for (Object c : kCubes) {
    const std::string cc = colour(c);
    add(table, "push_" + cc, "push", 160, {put(Subgoal::Kind::kOnTarget, c)},
        {"push the " + cc + " cube onto the target", "slide the " + cc + " cube to the target"},
        {"shove the " + cc + " cube onto the target"}, c == Object::kYellowCube, c == Object::kBlueCube);
    add(table, "basket_" + cc, "pick_place", 160, {put(Subgoal::Kind::kInBasket, c)},
        {"put the " + cc + " cube in the basket", "place the " + cc + " cube in the basket",
         "pick up the " + cc + " cube and put it in the basket"},
        {"move the " + cc + " cube into the basket", "drop the " + cc + " cube into the basket"}, c == Object::kRedCube,
        c == Object::kGreenCube);
  }
  // table: stack one cube on another, ten ordered pairs; two held out
  const std::pair<Object, Object> stacks[] = {{Object::kRedCube, Object::kBlueCube},    {Object::kBlueCube, Object::kRedCube},
                                              {Object::kGreenCube, Object::kYellowCube}, {Object::kYellowCube, Object::kGreenCube},
                                              {Object::kRedCube, Object::kGreenCube},    {Object::kGreenCube, Object::kBlueCube},
                                              {Object::kBlueCube, Object::kYellowCube},  {Object::kYellowCube, Object::kRedCube},
                                              {Object::kRedCube, Object::kYellowCube},   {Object::kBlueCube, Object::kGreenCube}};
  for (const auto& [a, b] : stacks) {
    const std::string ca = colour(a), cb = colour(b);
    const bool held = (a == Object::kRedCube && b == Object::kYellowCube) || (a == Object::kBlueCube && b == Object::kGreenCube);
    add(table, "stack_" + ca + "_on_" + cb, "stack", 160, {stack_goal(a, b)},
        {"stack the " + ca + " cube on the " + cb + " cube", "put the " + ca + " cube on top of the " + cb + " cube"},
        {"set the " + ca + " cube down on the " + cb + " cube"}, held, a == Object::kRedCube && b == Object::kBlueCube);
  }
  // cabinet: the drawer, the button, a cube into the drawer (green held out)
  add(cab, "open_drawer", "open_drawer", 120, {state_goal(Subgoal::Kind::kDrawerOpen)},
      {"open the drawer", "pull the drawer open"}, {"pull out the drawer"}, false, true);
  add(cab, "close_drawer", "close_drawer", 120, {state_goal(Subgoal::Kind::kDrawerClosed)},
      {"close the drawer", "push the drawer shut"}, {"shut the drawer"}, false, false);
  add(cab, "press_button", "press_button", 100, {state_goal(Subgoal::Kind::kButtonPressed)},
      {"press the button", "push the button"}, {"push down on the button"}, false, true);
  for (Object c : kCubes) {
    const std::string cc = colour(c);
    add(cab, "drawer_" + cc, "two_step", 300, {state_goal(Subgoal::Kind::kDrawerOpenForCube), put(Subgoal::Kind::kInDrawer, c)},
        {"open the drawer and put the " + cc + " cube in it", "put the " + cc + " cube in the drawer"},
        {"place the " + cc + " cube into the drawer"}, c == Object::kGreenCube, false);
  }
  return t;
}

}  // namespace

bool Subgoal::moves_object() const {
  switch (kind) {
    case Kind::kInBowl:
    case Kind::kOnPlate:
    case Kind::kInBasket:
    case Kind::kOnTarget:
    case Kind::kStackedOn:
    case Kind::kInDrawer: return true;
    default: return false;
  }
}

bool Subgoal::holds_for(const WorldState& ws, Object o) const {
  switch (kind) {
    case Kind::kInBowl: return in_bowl(ws, o);
    case Kind::kOnPlate: return on_plate(ws, o, fixture);
    case Kind::kInBasket: return in_basket(ws, o);
    case Kind::kOnTarget: return pushed_to_target(ws, o);
    case Kind::kStackedOn: return o != base && stacked(ws, o, base);
    case Kind::kInDrawer: return in_drawer(ws, o);
    case Kind::kDrawerOpen: return ws.fix(Fixture::kCabinet).active && ws.drawer_opening >= thresholds::kDrawerOpen;
    case Kind::kDrawerOpenForCube:
      return ws.fix(Fixture::kCabinet).active && ws.drawer_opening >= thresholds::kDrawerOpenForCube;
    case Kind::kDrawerClosed: return ws.fix(Fixture::kCabinet).active && ws.drawer_opening <= thresholds::kDrawerClosed;
    case Kind::kButtonPressed: return ws.fix(Fixture::kButton).active && ws.button_depth >= thresholds::kButtonPressed;
  }
  return false;
}

namespace {
// True when some object that no sub-goal of `goals` sends to g's place is there.
bool wrong_object_at(const std::vector<Subgoal>& goals, const Subgoal& g, const WorldState& ws) {
  if (!g.moves_object()) return false;
  for (std::size_t i = 0; i < kNumObjects; ++i) {
    const Object o = static_cast<Object>(i);
    bool sent_here = false;
    for (const Subgoal& h : goals)
      if (h.moves_object() && h.object == o && h.kind == g.kind && h.fixture == g.fixture && h.base == g.base) sent_here = true;
    if (!sent_here && ws.obj(o).active && g.holds_for(ws, o)) return true;
  }
  return false;
}
}  // namespace

std::vector<bool> TaskSpec::subgoals(const WorldState& ws) const {
  if (goals.empty()) throw SimError("task '" + id + "': no success predicate");
  std::vector<bool> out;
  for (const Subgoal& g : goals) out.push_back(g.holds(ws) && !(exclusive && wrong_object_at(goals, g, ws)));
  return out;
}

bool TaskSpec::wrong_object_at_goal(const WorldState& ws) const {
  if (!exclusive) return false;
  for (const Subgoal& g : goals)
    if (wrong_object_at(goals, g, ws)) return true;
  return false;
}

bool TaskSpec::success(const WorldState& ws) const {
  for (bool b : subgoals(ws))
    if (!b) return false;
  return true;
}

const std::vector<std::string>& suite_names() {
  static const std::vector<std::string> names = {"tabletop", "tabletop-goal"};
  return names;
}

const std::vector<TaskSpec>& all_tasks() {
  static const std::vector<TaskSpec> tasks = [] {
    std::vector<TaskSpec> a = build_tasks();
    for (auto& t : build_goal_tasks()) a.push_back(std::move(t));
    return a;
  }();
  return tasks;
}

std::vector<std::string> held_out_wordings() {
  std::vector<std::string> out;
  for (const auto& t : all_tasks())
    if (t.split != "train") out.insert(out.end(), t.instructions.begin(), t.instructions.end());
  return out;
}

std::vector<std::string> multi_object_wordings() {
  std::vector<std::string> out;
  for (const auto& t : all_tasks()) {
    int moved = 0;
    for (const auto& g : t.goals) moved += g.moves_object() ? 1 : 0;
    if (moved > 1) out.insert(out.end(), t.instructions.begin(), t.instructions.end());
  }
  return out;
}

const std::vector<TaskSpec>& suite_tasks(const std::string& suite) {
  static const auto by_suite = [] {
    std::vector<std::vector<TaskSpec>> v(suite_names().size());
    for (const auto& t : all_tasks())
      for (std::size_t i = 0; i < suite_names().size(); ++i)
        if (t.suite == suite_names()[i]) v[i].push_back(t);
    return v;
  }();
  for (std::size_t i = 0; i < suite_names().size(); ++i)
    if (suite == suite_names()[i]) return by_suite[i];
  throw SimError("unknown suite '" + suite + "' (expected tabletop or tabletop-goal)");
}

const std::vector<TaskSpec>& tabletop_tasks() { return suite_tasks("tabletop"); }

std::vector<std::string> task_ids(const std::string& suite) {
  std::vector<std::string> ids;
  for (const auto& t : suite_tasks(suite)) ids.push_back(t.id);
  return ids;
}

int task_index(const std::string& id) {
  const auto& tasks = all_tasks();
  for (std::size_t i = 0; i < tasks.size(); ++i)
    if (tasks[i].id == id) return static_cast<int>(i);
  std::string known;
  for (const auto& t : tabletop_tasks()) known += (known.empty() ? "" : ", ") + t.id;
  throw SimError("unknown task id '" + id + "' (expected one of: " + known + ", or a tabletop-goal id goal_*, listed in docs/sim.md)");
}

const TaskSpec& find_task(const std::string& id) { return all_tasks()[static_cast<std::size_t>(task_index(id))]; }

std::string suite_of(const std::vector<std::string>& ids) {
  if (ids.empty()) throw SimError("task list: empty, expected at least one task id");
  const std::string& s = find_task(ids.front()).suite;
  for (const auto& id : ids)
    if (find_task(id).suite != s)
      throw SimError("task list mixes suites: '" + ids.front() + "' is " + s + ", '" + id + "' is " + find_task(id).suite);
  return s;
}

std::vector<std::string> resolve_task_list(const std::string& list, const std::string& suite) {
  if (list == "all") return task_ids(suite);
  if (list == "train" || list == "held_out") {
    if (suite != "tabletop-goal")
      throw SimError("task list '" + list + "': only the tabletop-goal suite has a held-out part (suite " + suite + ")");
    std::vector<std::string> out;
    for (const auto& t : suite_tasks(suite))
      if ((t.split == "train") == (list == "train")) out.push_back(t.id);
    return out;
  }
  std::vector<std::string> out;
  std::set<std::string> seen;
  const auto last = list.find_last_not_of(' ');
  if (last != std::string::npos && list[last] == ',')  // getline drops a trailing empty field
    throw SimError("task list '" + list + "': an empty task id (a doubled or trailing comma?), expected 'all' or "
                   "comma-separated task ids");
  std::stringstream ss(list);
  std::string id;
  while (std::getline(ss, id, ',')) {
    while (!id.empty() && id.front() == ' ') id.erase(id.begin());
    while (!id.empty() && id.back() == ' ') id.pop_back();
    if (id.empty())
      throw SimError("task list '" + list + "': an empty task id (a doubled or trailing comma?), expected 'all' or "
                     "comma-separated task ids");
    task_index(id);  // throws for unknown ids
    if (!seen.insert(id).second) throw SimError("task list: task id '" + id + "' given twice");
    out.push_back(id);
  }
  if (out.empty()) throw SimError("task list: expected 'all' or comma-separated task ids, got '" + list + "'");
  return out;
}

// ------------------------------------------------------------------ sampling

namespace {

// A circle of the footprint of an item, relative to its origin.
struct Circle {
  double dx, dy, r;
};

std::vector<Circle> footprint(const Placement& p) {
  if (!p.is_fixture) return {{0, 0, 0.045}};
  switch (static_cast<Fixture>(p.item)) {
    case Fixture::kPlateLeft:
    case Fixture::kPlateRight: return {{0, 0, 0.07}};
    case Fixture::kBowl: return {{0, 0, 0.08}};
    case Fixture::kBasket: return {{0, 0, 0.12}};
    case Fixture::kTarget: return {{0, 0, 0.04}};
    case Fixture::kCabinet: return {{0, 0, 0.13}, {0, -0.19, 0.1}};  // body + pulled-out drawer and the gripper at its handle
    case Fixture::kButton: return {{0, 0, 0.06}};
  }
  return {};
}

double resting_height(Object o) {
  switch (o) {
    case Object::kPurpleCylinder: return 0.025;
    case Object::kOrangeBox: return 0.015;
    case Object::kWhiteBlock: return 0.03;
    default: return 0.02;
  }
}

// table area in which item origins may be placed
constexpr double kXMin = -0.3, kXMax = 0.3, kYMin = -0.22, kYMax = 0.26;

Range widen(Range r, double scale, double lo, double hi) {
  const double c = 0.5 * (r.lo + r.hi), h = 0.5 * (r.hi - r.lo) * scale;
  return {std::max(lo, c - h), std::min(hi, c + h)};
}

}  // namespace

InitialState sample_initial_state(const TaskSpec& task, const VariationConfig& variation, std::uint64_t seed) {
  variation.validate();
  if (task.slots.size() != task.slot_objects.size())
    throw SimError("task '" + task.id + "': " + std::to_string(task.slots.size()) + " slots for " +
                   std::to_string(task.slot_objects.size()) + " slot objects");
  detail::Rng rng(seed, /*stream=*/1);
  std::vector<Placement> items = task.placements;
  if (!task.slots.empty()) {  // the slot objects in a random order (Fisher-Yates on its own stream)
    detail::Rng perm(seed, /*stream=*/6);
    std::vector<Object> order = task.slot_objects;
    for (std::size_t i = order.size(); i > 1; --i)
      std::swap(order[i - 1], order[static_cast<std::size_t>(perm.next() % i)]);
    for (std::size_t i = 0; i < order.size(); ++i) {
      Placement p = task.slots[i];
      p.is_fixture = false;
      p.item = static_cast<int>(order[i]);
      items.push_back(p);
    }
  }
  // distractors: anywhere on the table, any yaw
  for (int i = 0; i < variation.n_distractors; ++i) {
    const Object o = static_cast<Object>(kNumObjects - kNumDistractors + static_cast<std::size_t>(i));
    items.push_back(obj(o, {-0.27, 0.27}, {-0.18, 0.22}, {-3.14159, 3.14159}));
  }
  for (int attempt = 0; attempt < 200; ++attempt) {
    InitialState s;
    struct Placed {
      double x, y;
      std::vector<Circle> fp;
    };
    std::vector<Placed> placed;
    bool ok = true;
    for (const Placement& p : items) {
      const Range rx = widen(p.x, variation.position_range_scale, kXMin, kXMax);
      const Range ry = widen(p.y, variation.position_range_scale, kYMin, kYMax);
      const auto fp = footprint(p);
      bool found = false;
      double x = 0, y = 0;
      for (int tries = 0; tries < 100 && !found; ++tries) {
        x = rng.uniform(rx.lo, rx.hi);
        y = rng.uniform(ry.lo, ry.hi);
        found = true;
        for (const Placed& q : placed)
          for (const Circle& a : fp)
            for (const Circle& b : q.fp)
              if (std::hypot(x + a.dx - q.x - b.dx, y + a.dy - q.y - b.dy) < a.r + b.r + 0.01) found = false;
      }
      if (!found) {
        ok = false;
        break;
      }
      placed.push_back({x, y, fp});
      if (p.is_fixture) {
        s.fixture_active[static_cast<std::size_t>(p.item)] = true;
        s.fixture_pos[static_cast<std::size_t>(p.item)] = {x, y, 0.0};
      } else {
        const Object o = static_cast<Object>(p.item);
        s.object_active[static_cast<std::size_t>(p.item)] = true;
        s.object_pos[static_cast<std::size_t>(p.item)] = {x, y, resting_height(o)};
        s.object_yaw[static_cast<std::size_t>(p.item)] = rng.uniform(p.yaw.lo, p.yaw.hi);
      }
    }
    if (!ok) continue;
    s.drawer_opening = rng.uniform(task.drawer_opening.lo, task.drawer_opening.hi);
    const double j = variation.ee_start_jitter;
    s.tcp_start = {rng.uniform(-j, j), -0.15 + rng.uniform(-j, j), 0.2 + rng.uniform(-j, j)};
    if (task.instructions.size() > 1)  // its own stream: the scene does not depend on the wording
      s.instruction = static_cast<int>(detail::Rng(seed, /*stream=*/7).next() % task.instructions.size());
    return s;
  }
  throw SimError("task '" + task.id + "': no overlap-free layout found for position_range_scale " +
                 std::to_string(variation.position_range_scale) + " and " + std::to_string(variation.n_distractors) +
                 " distractors (seed " + std::to_string(seed) + ")");
}

}  // namespace guard::sim
