// Grounding labels from the simulator state (see include/guard/sim/grounding.h).
#include "guard/sim/grounding.h"

#include <algorithm>

#include "guard/sim/sim_error.h"

namespace guard::sim {

std::array<float, kGroundingDims> grounding_labels(const TaskSpec& task, const WorldState& ws) {
  if (task.goals.empty()) throw SimError("task '" + task.id + "': no sub-goals to ground");
  const std::vector<bool> met = task.subgoals(ws);
  std::size_t cur = 0;
  while (cur + 1 < task.goals.size() && met[cur]) ++cur;
  const Subgoal& g = task.goals[cur];
  Vec3 target{}, place{};
  switch (g.kind) {
    case Subgoal::Kind::kInBowl: place = ws.fix(Fixture::kBowl).pos; break;
    case Subgoal::Kind::kOnPlate: place = ws.fix(g.fixture).pos; break;
    case Subgoal::Kind::kInBasket: place = ws.fix(Fixture::kBasket).pos; break;
    case Subgoal::Kind::kOnTarget: place = ws.fix(Fixture::kTarget).pos; break;
    case Subgoal::Kind::kStackedOn: place = ws.obj(g.base).pos; break;
    case Subgoal::Kind::kInDrawer: place = ws.drawer_pos; break;
    case Subgoal::Kind::kDrawerOpen:
    case Subgoal::Kind::kDrawerOpenForCube:
    case Subgoal::Kind::kDrawerClosed: place = ws.handle_pos; break;
    case Subgoal::Kind::kButtonPressed: place = ws.fix(Fixture::kButton).pos; break;
  }
  const bool object_goal = g.moves_object();
  target = object_goal ? ws.obj(g.object).pos : place;
  std::array<float, kGroundingDims> row{};
  row[kGroundTargetX] = static_cast<float>(target[0] / kGroundingScale);
  row[kGroundTargetY] = static_cast<float>(target[1] / kGroundingScale);
  row[kGroundPlaceX] = static_cast<float>(place[0] / kGroundingScale);
  row[kGroundPlaceY] = static_cast<float>(place[1] / kGroundingScale);
  row[kGroundDrawer] = ws.fix(Fixture::kCabinet).active ? static_cast<float>(ws.drawer_opening / 0.13) : 0.f;
  const int colour = static_cast<int>(g.object);
  row[kGroundColour] = object_goal && colour < 4 ? static_cast<float>(colour) : -1.f;
  row[kGroundHeld] = object_goal && ws.obj(g.object).grasped() ? 1.f : 0.f;
  row[kGroundKind] = static_cast<float>(static_cast<int>(g.kind));
  for (int c = 0; c < kNumNamedCubes; ++c) {
    const ObjectState& o = ws.obj(static_cast<Object>(c));
    row[kGroundCubesX + 2 * c] = o.active ? static_cast<float>(o.pos[0] / kGroundingScale) : 0.f;
    row[kGroundCubesX + 2 * c + 1] = o.active ? static_cast<float>(o.pos[1] / kGroundingScale) : 0.f;
  }
  return row;
}

}  // namespace guard::sim
