// What the trainer tests share (SmolVLA action stage, VLM stage, Pi0): writing demos in the
// simulation's HDF5 layout and a quick training configuration.
#pragma once

#include <cstdint>
#include <string>
#include <vector>

#include "guard/io/hdf5.h"
#include "guard/policies/smolvla/train.h"

namespace guard::testing {

// Writes demos in the simulation layout with their first n_cameras cameras (agentview, then
// eye-in-hand) and obs/grounding where a demo has rows, each group marked complete.
inline void write_demo_file(const std::string& path, const std::vector<smolvla::Demo>& demos, int n_cameras = 2) {
  const char* keys[] = {"obs/agentview_rgb", "obs/eye_in_hand_rgb"};
  auto f = io::Hdf5File::open(path, io::FileMode::kCreate);
  for (std::size_t i = 0; i < demos.size(); ++i) {
    const auto& d = demos[i];
    auto g = f.create_group("data/demo_" + std::to_string(i));
    g.set_attr("instruction", d.instruction);
    for (int cam = 0; cam < n_cameras; ++cam)
      g.write(keys[cam], d.cameras[static_cast<std::size_t>(cam)], {d.steps, d.height, d.width, 3});
    g.write("obs/robot_state", d.state, {d.steps, d.state_dim});
    g.write("actions", d.actions, {d.steps, d.action_dim});
    if (!d.grounding.empty()) g.write("obs/grounding", d.grounding, {d.steps, d.grounding_dim});
    g.mark_complete();
  }
  f.close();
}

// A few steps at a high learning rate with a short warm-up, random shift on, seed 9.
inline smolvla::TrainConfig quick_train_config(std::int64_t steps) {
  smolvla::TrainConfig t;
  t.steps = steps;
  t.batch_size = 4;
  t.lr = 3e-3;
  t.warmup_steps = 5;
  t.decay_lr = 1e-4;
  t.shift_pixels = 2;
  t.seed = 9;
  return t;
}

}  // namespace guard::testing
