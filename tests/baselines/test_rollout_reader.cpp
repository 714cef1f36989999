// read_rollout_features on a hand-written file with the `guard rollout` layout.
#include <gtest/gtest.h>

#include <filesystem>

#include "guard/baselines/rollout_reader.h"
#include "guard/io/hdf5.h"
#include "guard_test_config.h"

using namespace guard;
using namespace guard::baselines;

namespace {
std::string tmp_file(const std::string& name) {
  const auto dir = std::filesystem::path(GUARD_BINARY_DIR) / "tests" / "baselines_tmp";
  std::filesystem::create_directories(dir);
  return (dir / name).string();
}

void write_episode(io::Hdf5Group& data, const std::string& name, bool success, int task, int T, bool complete) {
  auto g = data.create_group(name);
  g.set_attr("success", success ? 1 : 0);
  g.set_attr("task_id", task);
  std::vector<float> emb(static_cast<std::size_t>(T) * 3), pv(static_cast<std::size_t>(T) * 2 * 4),
      ch(static_cast<std::size_t>(T) * 2 * 5 * 4), ee(static_cast<std::size_t>(T) * 2 * 5 * 3), ex(static_cast<std::size_t>(T) * 5 * 4);
  for (std::size_t i = 0; i < emb.size(); ++i) emb[i] = static_cast<float>(i);
  g.write("baselines/prefix_embedding", emb, {T, 3});
  g.write("baselines/pre_velocity", pv, {T, 2, 4});
  g.write("baselines/sampled_chunks", ch, {T, 2, 5, 4});
  g.write("baselines/sampled_ee", ee, {T, 2, 5, 3});
  g.write("baselines/executed_chunk", ex, {T, 5, 4});
  std::vector<double> f(static_cast<std::size_t>(T) * 7, 0.0);
  f[5] = 1.0;  // c_0 = 1
  f[7 + 0] = 0.25;
  g.write("guard/kv_top_10/features", f, {T, 7});
  if (complete) g.mark_complete();
}
}  // namespace

TEST(RolloutReader, ReadsTheRolloutLayout) {
  const auto path = tmp_file("rollouts.h5");
  {
    auto f = io::Hdf5File::open(path, io::FileMode::kCreate);
    auto data = f.create_group("data");
    write_episode(data, "ep_00000", true, 1, 4, true);
    write_episode(data, "ep_00001", false, 2, 6, true);
    write_episode(data, "ep_00002", false, 2, 6, false);  // in flight when killed
    f.close();
  }
  const auto set = read_rollout_features(path);
  ASSERT_EQ(set.size(), 2u);
  EXPECT_TRUE(set.problems().empty());
  const auto& a = set.rollouts[0];
  EXPECT_EQ(a.id, "ep_00000");
  EXPECT_FALSE(a.failed);
  EXPECT_TRUE(set.rollouts[1].failed);
  EXPECT_EQ(set.rollouts[1].task_id, 2);
  EXPECT_EQ(a.length(), 4u);
  EXPECT_EQ(a.stream(streams::kEmbedding).step_shape, std::vector<std::int64_t>({3}));
  EXPECT_EQ(a.stream(streams::kEmbedding).data[7], 7.0f);
  EXPECT_EQ(a.stream(streams::kPreVelocity).step_shape, std::vector<std::int64_t>({2, 4}));
  EXPECT_EQ(a.stream(streams::kActionSamples).step_shape, std::vector<std::int64_t>({2, 5, 4}));
  EXPECT_EQ(a.stream(streams::kEeSamples).step_shape, std::vector<std::int64_t>({2, 5, 3}));
  EXPECT_EQ(a.stream(streams::kExecutedChunk).step_shape, std::vector<std::int64_t>({5, 4}));
  EXPECT_EQ(a.stream(streams::kGuard).data[7], 0.25f);
  EXPECT_EQ(a.calib, std::vector<std::uint8_t>({1, 0, 0, 0}));

  RolloutReadOptions strict;
  strict.skip_incomplete = false;
  EXPECT_THROW(read_rollout_features(path, strict), std::runtime_error);
  RolloutReadOptions bad_variant;
  bad_variant.guard_variant = "kv_top_99";
  try {
    read_rollout_features(path, bad_variant);
    FAIL();
  } catch (const std::runtime_error& e) {
    EXPECT_NE(std::string(e.what()).find("guard/kv_top_99/features"), std::string::npos) << e.what();
  }
}
