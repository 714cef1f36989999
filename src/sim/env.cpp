// The tabletop environment (see include/guard/sim/env.h).
#include "guard/sim/env.h"

#include <mujoco/mujoco.h>
#include <nlohmann/json.hpp>

#include <algorithm>
#include <cmath>

#include "sim/mujoco_runtime.h"
#include "sim/renderer.h"
#include "sim/rng.h"

namespace guard::sim {

// ------------------------------------------------------------------ config

std::vector<std::string> EnvConfig::problems() const {
  std::vector<std::string> out;
  try {
    task_index(task_id);
  } catch (const SimError& e) {
    out.push_back(std::string("task_id: ") + e.what());
  }
  if (image_size != 64 && image_size != 96 && image_size != 128)
    out.push_back("image_size must be 64, 96 or 128, got " + std::to_string(image_size));
  if (max_steps < 0) out.push_back("max_steps must be >= 0 (0 = the task's limit), got " + std::to_string(max_steps));
  for (const auto& p : variation.problems()) out.push_back(p);
  return out;
}

void EnvConfig::validate() const {
  const auto p = problems();
  if (p.empty()) return;
  std::string msg = "invalid env config: ";
  for (std::size_t i = 0; i < p.size(); ++i) msg += (i ? "; " : "") + p[i];
  throw SimError(msg);
}

std::string EnvConfig::to_json() const {
  nlohmann::json j = {{"task_id", task_id},
                      {"image_size", image_size},
                      {"render", render},
                      {"variation", nlohmann::json::parse(variation.to_json())},
                      {"scene_path", scene_path},
                      {"max_steps", max_steps},
                      {"action_scale", kActionScale},
                      {"substeps", kSubsteps},
                      {"timestep", 0.002}};
  return j.dump();
}

EnvConfig EnvConfig::from_json(const std::string& text) {
  nlohmann::json j;
  try {
    j = nlohmann::json::parse(text);
  } catch (const std::exception& e) {
    throw SimError(std::string("env config: expected a JSON object: ") + e.what());
  }
  if (!j.is_object()) throw SimError("env config: expected a JSON object");
  EnvConfig c;
  try {
    if (j.contains("task_id")) c.task_id = j.at("task_id").get<std::string>();
    if (j.contains("image_size")) c.image_size = j.at("image_size").get<int>();
    if (j.contains("render")) c.render = j.at("render").get<bool>();
    if (j.contains("scene_path")) c.scene_path = j.at("scene_path").get<std::string>();
    if (j.contains("max_steps")) c.max_steps = j.at("max_steps").get<int>();
  } catch (const std::exception& e) {
    throw SimError(std::string("env config: a field has the wrong type: ") + e.what());
  }
  if (j.contains("variation")) c.variation = VariationConfig::from_json(j.at("variation").dump());
  return c;
}

// ------------------------------------------------------------------ Env

namespace {

constexpr double kWorkspaceLo[3] = {-0.32, -0.32, 0.005};  // tcp limits (m)
constexpr double kWorkspaceHi[3] = {0.32, 0.30, 0.30};
constexpr double kFingerOpen = 0.05;                       // finger joint target at grip = -1
constexpr int kHiddenGroup = 5;                            // geom group the renderer does not draw

double clampd(double v, double lo, double hi) { return std::min(hi, std::max(lo, v)); }

}  // namespace

struct Env::Impl {
  EnvConfig cfg;
  const TaskSpec* task = nullptr;
  std::string scene_name;
  mjModel* m = nullptr;
  mjData* d = nullptr;
  std::unique_ptr<detail::Renderer> renderer;

  // ids and addresses in the model
  std::array<int, kNumObjects> obj_body{}, obj_qpos{}, obj_dof{};
  std::array<int, kNumFixtures> fix_body{}, fix_mocap{};
  int ee_body = -1, ee_mocap = -1, tcp_site = -1;
  int ee_qpos[3]{}, ee_dof[3]{};
  int finger_qpos[2]{}, finger_dof[2]{}, finger_geom[2]{}, finger_act[2]{};
  int drawer_body = -1, drawer_qpos = -1, button_qpos = -1, handle_geom = -1, table_geom = -1, table_body_geom = -1;
  int cam_agent = -1, cam_wrist = -1;
  mjtNum ee_home[3]{}, tcp_offset[3]{};

  // pristine visual parameters (restored before each reset's jitter)
  std::vector<float> base_geom_rgba, base_light_diffuse, base_light_dir;
  std::vector<int> base_contype, base_conaffinity, base_group;
  std::vector<mjtNum> base_damping;
  float base_head_diffuse[3]{};

  InitialState init;
  std::uint64_t seed = 0;
  int steps = 0;
  bool success = false;
  bool wrong_object = false;  // TaskSpec::wrong_object_at_goal in the current state (ends the episode)
  detail::Rng noise{0, 3};
  detail::Rng push_rng{0, 4};  // detours (variation.action_push), their own stream
  int push_left = 0;           // executed steps the current push still overrides
  double push_xy[2]{};
  SimCounters counters;

  ~Impl() {
    renderer.reset();
    if (d) mj_deleteData(d);
    if (m) mj_deleteModel(m);
  }

  int need(mjtObj type, const char* name, const char* kind, std::vector<std::string>* missing) const {
    const int id = mj_name2id(m, type, name);
    if (id < 0) missing->push_back(std::string(kind) + " '" + name + "'");
    return id;
  }

  void bind() {
    std::vector<std::string> missing;
    auto joint = [&](const char* name, int* qpos, int* dof) {
      const int j = need(mjOBJ_JOINT, name, "joint", &missing);
      if (j >= 0) {
        *qpos = m->jnt_qposadr[j];
        if (dof) *dof = m->jnt_dofadr[j];
      }
      return j;
    };
    for (std::size_t i = 0; i < kNumObjects; ++i) {
      const char* name = object_name(static_cast<Object>(i));
      obj_body[i] = need(mjOBJ_BODY, name, "body", &missing);
      const int j = joint(name, &obj_qpos[i], &obj_dof[i]);
      if (j >= 0 && m->jnt_type[j] != mjJNT_FREE) missing.push_back(std::string("free joint '") + name + "'");
    }
    for (std::size_t i = 0; i < kNumFixtures; ++i) {
      const char* name = fixture_name(static_cast<Fixture>(i));
      fix_body[i] = need(mjOBJ_BODY, name, "body", &missing);
      fix_mocap[i] = fix_body[i] >= 0 ? m->body_mocapid[fix_body[i]] : -1;
      if (fix_body[i] >= 0 && fix_mocap[i] < 0) missing.push_back(std::string("mocap body '") + name + "'");
    }
    ee_body = need(mjOBJ_BODY, "ee", "body", &missing);
    const int mocap_body = need(mjOBJ_BODY, "mocap", "body", &missing);
    ee_mocap = mocap_body >= 0 ? m->body_mocapid[mocap_body] : -1;
    if (mocap_body >= 0 && ee_mocap < 0) missing.push_back("mocap body 'mocap'");
    tcp_site = need(mjOBJ_SITE, "tcp", "site", &missing);
    const char* ee_joints[3] = {"ee_x", "ee_y", "ee_z"};
    for (int k = 0; k < 3; ++k) joint(ee_joints[k], &ee_qpos[k], &ee_dof[k]);
    const char* fingers[2] = {"finger_l", "finger_r"};
    for (int k = 0; k < 2; ++k) {
      joint(fingers[k], &finger_qpos[k], &finger_dof[k]);
      finger_geom[k] = need(mjOBJ_GEOM, fingers[k], "geom", &missing);
      finger_act[k] = need(mjOBJ_ACTUATOR, fingers[k], "actuator", &missing);
    }
    drawer_body = need(mjOBJ_BODY, "drawer", "body", &missing);
    joint("drawer", &drawer_qpos, nullptr);
    joint("button", &button_qpos, nullptr);
    handle_geom = need(mjOBJ_GEOM, "drawer_handle", "geom", &missing);
    table_geom = need(mjOBJ_GEOM, "table", "geom", &missing);
    table_body_geom = mj_name2id(m, mjOBJ_GEOM, "table_body");  // optional visual slab
    cam_agent = need(mjOBJ_CAMERA, "agentview", "camera", &missing);
    cam_wrist = need(mjOBJ_CAMERA, "eye_in_hand", "camera", &missing);
    if (!missing.empty()) {
      std::string msg = scene_name + ": the scene lacks what the tabletop tasks need: ";
      for (std::size_t i = 0; i < missing.size(); ++i) msg += (i ? ", " : "") + missing[i];
      throw SimError(msg);
    }
    for (int k = 0; k < 3; ++k) {
      ee_home[k] = m->body_pos[3 * ee_body + k];
      tcp_offset[k] = m->site_pos[3 * tcp_site + k];
    }
    base_geom_rgba.assign(m->geom_rgba, m->geom_rgba + 4 * m->ngeom);
    base_contype.assign(m->geom_contype, m->geom_contype + m->ngeom);
    base_conaffinity.assign(m->geom_conaffinity, m->geom_conaffinity + m->ngeom);
    base_group.assign(m->geom_group, m->geom_group + m->ngeom);
    base_damping.assign(m->dof_damping, m->dof_damping + m->nv);
    base_light_diffuse.assign(m->light_diffuse, m->light_diffuse + 3 * m->nlight);
    base_light_dir.assign(m->light_dir, m->light_dir + 3 * m->nlight);
    for (int k = 0; k < 3; ++k) base_head_diffuse[k] = m->vis.headlight.diffuse[k];
  }

  // restores the pristine colours and lights, then jitters them from seed
  void apply_visual_variation(std::uint64_t s) {
    std::copy(base_geom_rgba.begin(), base_geom_rgba.end(), m->geom_rgba);
    std::copy(base_light_diffuse.begin(), base_light_diffuse.end(), m->light_diffuse);
    std::copy(base_light_dir.begin(), base_light_dir.end(), m->light_dir);
    for (int k = 0; k < 3; ++k) m->vis.headlight.diffuse[k] = base_head_diffuse[k];
    const double cj = cfg.variation.color_jitter, lj = cfg.variation.light_jitter;
    if (cj <= 0 && lj <= 0) return;
    detail::Rng rng(s, 2);
    if (cj > 0) {
      // one offset per body (objects, fixtures, drawer, button) and one for the table
      std::vector<std::array<float, 3>> body_shift(static_cast<std::size_t>(m->nbody));
      for (auto& sh : body_shift)
        for (auto& c : sh) c = static_cast<float>(rng.uniform(-cj, cj));
      std::array<float, 3> table_shift{};
      for (auto& c : table_shift) c = static_cast<float>(rng.uniform(-cj, cj));
      for (int g = 0; g < m->ngeom; ++g) {
        const int b = m->geom_bodyid[g];
        const bool table = g == table_geom || g == table_body_geom;
        const bool jitter = table || (b != 0 && b != ee_body && m->body_parentid[b] != ee_body);
        if (!jitter) continue;
        const auto& sh = table ? table_shift : body_shift[static_cast<std::size_t>(b)];
        for (int c = 0; c < 3; ++c) m->geom_rgba[4 * g + c] = static_cast<float>(clampd(m->geom_rgba[4 * g + c] + sh[c], 0, 1));
      }
    }
    if (lj > 0) {
      for (int l = 0; l < m->nlight; ++l) {
        const double scale = 1 + rng.uniform(-lj, lj);
        for (int c = 0; c < 3; ++c) m->light_diffuse[3 * l + c] = static_cast<float>(clampd(m->light_diffuse[3 * l + c] * scale, 0, 1));
        m->light_dir[3 * l + 0] += static_cast<float>(rng.uniform(-lj, lj));
        m->light_dir[3 * l + 1] += static_cast<float>(rng.uniform(-lj, lj));
      }
      const double hs = 1 + 0.5 * rng.uniform(-lj, lj);
      for (int c = 0; c < 3; ++c) m->vis.headlight.diffuse[c] = static_cast<float>(clampd(base_head_diffuse[c] * hs, 0, 1));
    }
  }

  // Parked bodies (not in this episode) get no contacts, a huge joint damping
  // (integrated implicitly by MuJoCo's Euler) and geom group 5 (not rendered),
  // so they cost nothing and stay put; active ones get their model values back.
  void apply_parking() {
    std::copy(base_contype.begin(), base_contype.end(), m->geom_contype);
    std::copy(base_conaffinity.begin(), base_conaffinity.end(), m->geom_conaffinity);
    std::copy(base_damping.begin(), base_damping.end(), m->dof_damping);
    std::copy(base_group.begin(), base_group.end(), m->geom_group);
    std::vector<char> parked(static_cast<std::size_t>(m->nbody), 0);
    for (std::size_t i = 0; i < kNumObjects; ++i)
      if (!init.object_active[i]) parked[static_cast<std::size_t>(obj_body[i])] = 1;
    for (std::size_t i = 0; i < kNumFixtures; ++i)
      if (!init.fixture_active[i]) parked[static_cast<std::size_t>(fix_body[i])] = 1;
    for (int b = 1; b < m->nbody; ++b)  // children of parked bodies (drawer, button cap)
      if (parked[static_cast<std::size_t>(m->body_parentid[b])]) parked[static_cast<std::size_t>(b)] = 1;
    for (int g = 0; g < m->ngeom; ++g)
      if (parked[static_cast<std::size_t>(m->geom_bodyid[g])]) {
        m->geom_contype[g] = m->geom_conaffinity[g] = 0;
        m->geom_group[g] = kHiddenGroup;
      }
    for (int v = 0; v < m->nv; ++v)
      if (parked[static_cast<std::size_t>(m->dof_bodyid[v])]) m->dof_damping[v] = 1e6;
  }

  void set_tcp_command(const mjtNum tcp[3]) {
    for (int k = 0; k < 3; ++k) d->mocap_pos[3 * ee_mocap + k] = tcp[k] - tcp_offset[k];
  }

  void reset(std::uint64_t s) {
    seed = s;
    init = sample_initial_state(*task, cfg.variation, s);
    apply_visual_variation(s);
    apply_parking();
    mj_resetData(m, d);
    // gripper: ee joints are offsets from the body's home position
    for (int k = 0; k < 3; ++k) {
      const mjtNum body = init.tcp_start[static_cast<std::size_t>(k)] - tcp_offset[k];
      d->qpos[ee_qpos[k]] = body - ee_home[k];
    }
    set_tcp_command(init.tcp_start.data());
    for (int k = 0; k < 2; ++k) {
      d->qpos[finger_qpos[k]] = kFingerOpen;
      d->ctrl[finger_act[k]] = kFingerOpen;
    }
    // objects: on the table or parked behind the front camera
    for (std::size_t i = 0; i < kNumObjects; ++i) {
      mjtNum* q = d->qpos + obj_qpos[i];
      if (init.object_active[i]) {
        for (int k = 0; k < 3; ++k) q[k] = init.object_pos[i][static_cast<std::size_t>(k)];
        const double yaw = init.object_yaw[i];
        q[3] = std::cos(0.5 * yaw);
        q[4] = 0;
        q[5] = 0;
        q[6] = std::sin(0.5 * yaw);
      } else {
        q[0] = 0.25 * static_cast<double>(i);
        q[1] = -2.5;
        q[2] = m->qpos0[obj_qpos[i] + 2];
        q[3] = 1;
        q[4] = q[5] = q[6] = 0;
      }
    }
    for (std::size_t i = 0; i < kNumFixtures; ++i) {
      mjtNum* p = d->mocap_pos + 3 * fix_mocap[i];
      if (init.fixture_active[i]) {
        for (int k = 0; k < 3; ++k) p[k] = init.fixture_pos[i][static_cast<std::size_t>(k)];
      } else {
        p[0] = -1.0 - 0.4 * static_cast<double>(i);
        p[1] = -3.0;
        p[2] = -0.75;
      }
    }
    d->qpos[drawer_qpos] = init.drawer_opening;
    d->qpos[button_qpos] = 0;
    mj_forward(m, d);
    steps = 0;
    noise = detail::Rng(s, 3);
    push_rng = detail::Rng(s, 4);
    push_left = 0;
    const WorldState ws = world_state();
    success = task->success(ws);
    wrong_object = task->wrong_object_at_goal(ws);
  }

  void step(const Action& action) {
    double a[4];
    for (int k = 0; k < 4; ++k) {
      double v = action[static_cast<std::size_t>(k)];
      if (!std::isfinite(v)) {
        ++counters.nonfinite_actions;
        v = 0;
      }
      if (cfg.variation.action_noise > 0) v += cfg.variation.action_noise * noise.normal();
      a[k] = clampd(v, -1, 1);
    }
    if (cfg.variation.action_push > 0) {
      if (push_left == 0 && push_rng.uniform01() < cfg.variation.action_push) {
        const double ang = push_rng.uniform(0, 2 * M_PI), mag = push_rng.uniform(0.4, 1.0);
        push_xy[0] = mag * std::cos(ang);
        push_xy[1] = mag * std::sin(ang);
        push_left = VariationConfig::kPushSteps;
      }
      if (push_left > 0) {
        a[0] = push_xy[0];
        a[1] = push_xy[1];
        --push_left;
      }
    }
    mjtNum tcp[3];
    for (int k = 0; k < 3; ++k) {
      tcp[k] = d->mocap_pos[3 * ee_mocap + k] + tcp_offset[k] + a[k] * kActionScale;
      tcp[k] = clampd(tcp[k], kWorkspaceLo[k], kWorkspaceHi[k]);
    }
    set_tcp_command(tcp);
    const double finger = 0.5 * kFingerOpen * (1 - a[3]);
    for (int k = 0; k < 2; ++k) d->ctrl[finger_act[k]] = finger;
    int warn_before = 0;
    for (int w = 0; w < mjNWARNING; ++w) warn_before += d->warning[w].number;
    for (int s = 0; s < kSubsteps; ++s) mj_step(m, d);
    int warn_after = 0;
    for (int w = 0; w < mjNWARNING; ++w) warn_after += d->warning[w].number;
    counters.physics_warnings += warn_after - warn_before;
    ++steps;
    const WorldState ws = world_state();
    success = task->success(ws);
    wrong_object = task->wrong_object_at_goal(ws);
  }

  WorldState world_state() const {
    WorldState ws;
    for (int k = 0; k < 3; ++k) {
      ws.tcp_pos[static_cast<std::size_t>(k)] = d->site_xpos[3 * tcp_site + k];
      ws.tcp_vel[static_cast<std::size_t>(k)] = d->qvel[ee_dof[k]];
    }
    ws.gripper_opening = d->qpos[finger_qpos[0]] + d->qpos[finger_qpos[1]];
    ws.gripper_opening_vel = d->qvel[finger_dof[0]] + d->qvel[finger_dof[1]];
    for (std::size_t i = 0; i < kNumObjects; ++i) {
      ObjectState& o = ws.objects[i];
      o.active = init.object_active[i];
      const int b = obj_body[i];
      for (int k = 0; k < 3; ++k) {
        o.pos[static_cast<std::size_t>(k)] = d->xpos[3 * b + k];
        o.vel[static_cast<std::size_t>(k)] = d->qvel[obj_dof[i] + k];
      }
      const mjtNum* q = d->xquat + 4 * b;
      o.yaw = std::atan2(2 * (q[0] * q[3] + q[1] * q[2]), 1 - 2 * (q[2] * q[2] + q[3] * q[3]));
    }
    for (int c = 0; c < d->ncon; ++c) {
      const mjContact& con = d->contact[c];
      for (int side = 0; side < 2; ++side) {
        const int other = con.geom1 == finger_geom[side] ? con.geom2 : con.geom2 == finger_geom[side] ? con.geom1 : -1;
        if (other < 0) continue;
        const int b = m->geom_bodyid[other];
        for (std::size_t i = 0; i < kNumObjects; ++i)
          if (obj_body[i] == b) (side == 0 ? ws.objects[i].touching_left : ws.objects[i].touching_right) = true;
      }
    }
    for (std::size_t i = 0; i < kNumFixtures; ++i) {
      ws.fixtures[i].active = init.fixture_active[i];
      for (int k = 0; k < 3; ++k) ws.fixtures[i].pos[static_cast<std::size_t>(k)] = d->mocap_pos[3 * fix_mocap[i] + k];
    }
    ws.drawer_opening = d->qpos[drawer_qpos];
    for (int k = 0; k < 3; ++k) {
      ws.drawer_pos[static_cast<std::size_t>(k)] = d->xpos[3 * drawer_body + k];
      ws.handle_pos[static_cast<std::size_t>(k)] = d->geom_xpos[3 * handle_geom + k];
    }
    ws.button_depth = std::max(0.0, -static_cast<double>(d->qpos[button_qpos]));
    ws.time = d->time;
    return ws;
  }

  Observation observe() {
    Observation o;
    const WorldState ws = world_state();
    for (int k = 0; k < 3; ++k) {
      o.robot_state[static_cast<std::size_t>(k)] = static_cast<float>(ws.tcp_pos[static_cast<std::size_t>(k)]);
      o.robot_state[static_cast<std::size_t>(4 + k)] = static_cast<float>(ws.tcp_vel[static_cast<std::size_t>(k)]);
    }
    o.robot_state[3] = static_cast<float>(ws.gripper_opening);
    o.robot_state[7] = static_cast<float>(ws.gripper_opening_vel);
    o.instruction = task->instructions[static_cast<std::size_t>(init.instruction)];
    if (cfg.render) {
      const int n = cfg.image_size;
      o.height = o.width = n;
      o.agentview_rgb.resize(static_cast<std::size_t>(n) * n * 3);
      o.eye_in_hand_rgb.resize(static_cast<std::size_t>(n) * n * 3);
      renderer->render_pair(m, d, cam_agent, cam_wrist, n, o.agentview_rgb.data(), o.eye_in_hand_rgb.data());
    }
    return o;
  }

  int camera_id(const std::string& name) const {
    if (name == "agentview") return cam_agent;
    if (name == "eye_in_hand") return cam_wrist;
    throw SimError("unknown camera '" + name + "' (expected agentview or eye_in_hand)");
  }
};

Env::Env(const EnvConfig& cfg) : impl_(std::make_unique<Impl>()) {
  cfg.validate();
  Impl& s = *impl_;
  s.cfg = cfg;
  s.task = &find_task(cfg.task_id);
  s.scene_name = cfg.scene_path.empty() ? std::string("built-in scene (assets/sim/tabletop.xml)") : cfg.scene_path;
  s.m = detail::load_model(cfg.scene_path);
  s.d = mj_makeData(s.m);
  if (!s.d) throw SimError(s.scene_name + ": mj_makeData failed (out of memory?)");
  s.bind();
  if (cfg.render) s.renderer = std::make_unique<detail::Renderer>(s.m, std::max(cfg.image_size, 128));
  s.reset(0);
}

Env::~Env() = default;
Env::Env(Env&&) noexcept = default;
Env& Env::operator=(Env&&) noexcept = default;

Observation Env::reset(std::uint64_t seed) {
  impl_->reset(seed);
  return impl_->observe();
}

Observation Env::step(const Action& action) {
  impl_->step(action);
  return impl_->observe();
}

bool Env::success() const { return impl_->success; }
bool Env::done() const { return impl_->success || impl_->wrong_object || impl_->steps >= max_steps(); }
bool Env::wrong_object_at_goal() const { return impl_->wrong_object; }
int Env::steps() const { return impl_->steps; }
int Env::max_steps() const { return impl_->cfg.max_steps > 0 ? impl_->cfg.max_steps : impl_->task->max_steps; }
std::uint64_t Env::seed() const { return impl_->seed; }
const TaskSpec& Env::task() const { return *impl_->task; }
const std::string& Env::task_id() const { return impl_->task->id; }
const std::string& Env::instruction() const { return impl_->task->instructions[static_cast<std::size_t>(impl_->init.instruction)]; }
const EnvConfig& Env::config() const { return impl_->cfg; }
const InitialState& Env::initial_state() const { return impl_->init; }
WorldState Env::world_state() const { return impl_->world_state(); }
Observation Env::observe() { return impl_->observe(); }
SimCounters Env::counters() const { return impl_->counters; }
const void* Env::raw_model() const { return impl_->m; }
const void* Env::raw_data() const { return impl_->d; }
void Env::physics_step() { mj_step(impl_->m, impl_->d); }

std::vector<std::uint8_t> Env::render_camera(const std::string& camera, int size) {
  Impl& s = *impl_;
  if (!s.renderer) throw SimError("render_camera: rendering is off (EnvConfig::render = false)");
  std::vector<std::uint8_t> out(static_cast<std::size_t>(size) * size * 3);
  s.renderer->render(s.m, s.d, s.camera_id(camera), size, out.data());
  return out;
}

std::array<double, 3> Env::project(const std::string& camera, const Vec3& p, int size) const {
  const Impl& s = *impl_;
  const int c = s.camera_id(camera);
  const mjtNum* pos = s.d->cam_xpos + 3 * c;
  const mjtNum* R = s.d->cam_xmat + 9 * c;  // columns: camera x, y, z axes in world
  double local[3];
  for (int i = 0; i < 3; ++i) {
    local[i] = 0;
    for (int k = 0; k < 3; ++k) local[i] += R[3 * k + i] * (p[static_cast<std::size_t>(k)] - pos[k]);
  }
  const double depth = -local[2];
  const double f = 0.5 * size / std::tan(0.5 * s.m->cam_fovy[c] * M_PI / 180.0);
  if (depth <= 0) return {0, 0, depth};
  return {0.5 * size - f * local[1] / depth, 0.5 * size + f * local[0] / depth, depth};
}

std::string mujoco_version() {
  const int v = mj_version();  // e.g. 222
  return std::to_string(v / 100) + "." + std::to_string(v / 10 % 10) + "." + std::to_string(v % 10);
}

}  // namespace guard::sim
