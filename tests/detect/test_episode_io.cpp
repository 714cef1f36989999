// Episode sets in HDF5: exact round trip, h5py readability (independent reader),
// truncated and malformed files.
#include <gtest/gtest.h>

#include <cstdio>
#include <filesystem>
#include <fstream>
#include <random>
#include <sstream>

#include "guard/detect/episode_io.h"
#include "guard/io/hdf5.h"
#include "guard_test_config.h"

namespace guard {
namespace {

std::string tmp(const std::string& name) {
  const auto dir = std::filesystem::path(GUARD_BINARY_DIR) / "tests" / "detect_tmp";
  std::filesystem::create_directories(dir);
  return (dir / name).string();
}

EpisodeSet random_set(int n, int F, uint64_t seed) {
  std::mt19937_64 rng(seed);
  std::normal_distribution<float> g(0.f, 1.f);
  EpisodeSet s;
  for (int f = 0; f < F; ++f) s.feature_names.push_back("f" + std::to_string(f));
  for (int i = 0; i < n; ++i) {
    Episode e;
    e.id = "ep_" + std::to_string(n - i);  // names not in file order
    e.task_id = i % 3;
    e.failed = i % 2 == 1;
    e.n_features = F;
    const int T = 5 + i * 3;
    for (int k = 0; k < T * F; ++k) e.x.push_back(g(rng));
    for (int t = 0; t < T; ++t) e.calib.push_back(t < 2 ? 1 : 0);
    s.episodes.push_back(e);
  }
  return s;
}

TEST(EpisodeIo, RoundTripIsExact) {
  const auto s = random_set(6, 7, 1);
  const auto path = tmp("roundtrip.h5");
  write_episode_set(path, s);
  const auto r = read_episode_set(path);
  EXPECT_EQ(r.feature_names, s.feature_names);
  ASSERT_EQ(r.size(), s.size());
  for (std::size_t i = 0; i < s.size(); ++i) {
    EXPECT_EQ(r.episodes[i].id, s.episodes[i].id);
    EXPECT_EQ(r.episodes[i].task_id, s.episodes[i].task_id);
    EXPECT_EQ(r.episodes[i].failed, s.episodes[i].failed);
    EXPECT_EQ(r.episodes[i].x, s.episodes[i].x);
    EXPECT_EQ(r.episodes[i].calib, s.episodes[i].calib);
  }
  // another feature dimension (a baseline's stream)
  const auto s3 = random_set(3, 3, 2);
  write_episode_set(tmp("f3.h5"), s3);
  EXPECT_EQ(read_episode_set(tmp("f3.h5")).episodes[2].x, s3.episodes[2].x);
}

TEST(EpisodeIo, ReadableWithH5py) {
  const auto s = random_set(4, 7, 3);
  const auto path = tmp("h5py.h5");
  write_episode_set(path, s);
  const auto script = tmp("read.py");
  std::ofstream(script) << "import h5py, json, sys\n"
                           "f = h5py.File(sys.argv[1], 'r')\n"
                           "assert f.attrs['format'] == 'guard.episode_set'\n"
                           "names = json.loads(f.attrs['feature_names'])\n"
                           "eps = sorted(f['episodes'].items(), key=lambda kv: int(kv[1].attrs['index']))\n"
                           "for k, g in eps:\n"
                           "    x = g['x'][()]\n"
                           "    print(k, int(g.attrs['failed']), int(g.attrs['task_id']), x.shape[0], x.shape[1],\n"
                           "          '%.6f' % float(x[:, 0].sum()), int(g['calib'][()].sum()), len(names))\n";
  const auto out = tmp("h5py.txt");
  const std::string cmd = std::string(GUARD_SYSTEM_PYTHON) + " " + script + " " + path + " > " + out + " 2>&1";
  ASSERT_EQ(std::system(cmd.c_str()), 0) << "python failed; see " << out;
  std::ifstream in(out);
  for (const auto& e : s.episodes) {
    std::string id;
    int failed, task, T, F, cal, nn;
    double sum0;
    ASSERT_TRUE(in >> id >> failed >> task >> T >> F >> sum0 >> cal >> nn);
    EXPECT_EQ(id, e.id);
    EXPECT_EQ(failed, e.failed ? 1 : 0);
    EXPECT_EQ(task, e.task_id);
    EXPECT_EQ(T, static_cast<int>(e.length()));
    EXPECT_EQ(F, 7);
    EXPECT_EQ(nn, 7);
    double ref = 0;
    for (std::size_t t = 0; t < e.length(); ++t) ref += e.at(t, 0);
    EXPECT_NEAR(sum0, ref, 1e-4);
    EXPECT_EQ(cal, 2);
  }
}

TEST(EpisodeIo, TruncatedFileGivesAnErrorNamingTheFile) {
  const auto s = random_set(5, 7, 4);
  const auto path = tmp("truncated.h5");
  write_episode_set(path, s);
  const auto size = std::filesystem::file_size(path);
  std::filesystem::resize_file(path, size / 2);
  try {
    read_episode_set(path);
    FAIL() << "expected an error";
  } catch (const std::exception& e) {
    EXPECT_NE(std::string(e.what()).find("truncated.h5"), std::string::npos) << e.what();
  }
}

TEST(EpisodeIo, MalformedFilesNameEpisodeAndField) {
  auto expect_error = [](const std::string& path, const std::vector<std::string>& parts) {
    try {
      read_episode_set(path);
      FAIL() << "expected an error for " << path;
    } catch (const std::exception& e) {
      for (const auto& p : parts) EXPECT_NE(std::string(e.what()).find(p), std::string::npos) << e.what();
    }
  };
  const auto s = random_set(3, 7, 5);
  // missing calib dataset
  auto path = tmp("nocalib.h5");
  write_episode_set(path, s);
  {
    auto f = io::Hdf5File::open(path, io::FileMode::kReadWrite);
    f.open_group("episodes/ep_2").remove("calib");
  }
  expect_error(path, {"episode 'ep_2'", "calib", "missing"});
  // x stored as float64
  path = tmp("f64.h5");
  write_episode_set(path, s);
  {
    auto f = io::Hdf5File::open(path, io::FileMode::kReadWrite);
    auto g = f.open_group("episodes/ep_1");
    g.remove("x");
    std::vector<double> x(s.episodes[2].x.begin(), s.episodes[2].x.end());
    g.write<double>("x", x, {static_cast<int64_t>(s.episodes[2].length()), 7});
  }
  expect_error(path, {"episode 'ep_1'", "field x", "float32"});
  // wrong feature count
  path = tmp("cols.h5");
  write_episode_set(path, s);
  {
    auto f = io::Hdf5File::open(path, io::FileMode::kReadWrite);
    auto g = f.open_group("episodes/ep_3");
    g.remove("x");
    g.write<float>("x", std::vector<float>(10, 0.f), {2, 5});
  }
  expect_error(path, {"episode 'ep_3'", "field x", "(T, 7)"});
  // an episode group missing (count mismatch) and an incomplete group
  path = tmp("missing.h5");
  write_episode_set(path, s);
  {
    auto f = io::Hdf5File::open(path, io::FileMode::kReadWrite);
    f.open_group("episodes").remove("ep_3");
  }
  expect_error(path, {"n_episodes", "3", "2"});
  path = tmp("incomplete.h5");
  write_episode_set(path, s);
  {
    auto f = io::Hdf5File::open(path, io::FileMode::kReadWrite);
    f.open_group("episodes/ep_1").remove_attr("complete");
  }
  expect_error(path, {"episode 'ep_1'", "incomplete"});
  EpisodeReadOptions skip;
  skip.skip_incomplete = true;
  EXPECT_EQ(read_episode_set(path, skip).size(), 2u);
  // NaN feature written by someone else
  path = tmp("nan.h5");
  write_episode_set(path, s);
  {
    auto f = io::Hdf5File::open(path, io::FileMode::kReadWrite);
    auto g = f.open_group("episodes/ep_2");
    g.remove("x");
    auto x = s.episodes[1].x;
    x[3] = NAN;
    g.write<float>("x", x, {static_cast<int64_t>(s.episodes[1].length()), 7});
  }
  expect_error(path, {"episode 'ep_2'", "field x", "non-finite"});
  // not an episode set at all
  path = tmp("other.h5");
  { auto f = io::Hdf5File::open(path, io::FileMode::kCreate); }
  expect_error(path, {"other.h5", "format"});
  // writing refuses invalid sets
  auto bad = s;
  bad.episodes[0].calib.pop_back();
  EXPECT_THROW(write_episode_set(tmp("bad.h5"), bad), std::invalid_argument);
}

}  // namespace
}  // namespace guard

namespace guard {
namespace {

TEST(RolloutStream, ReadsAStreamOfARolloutFile) {
  // three episode groups in the rollout layout of docs/rollout.md, the last one incomplete
  const auto path = tmp("rollouts.h5");
  {
    auto f = io::Hdf5File::open(path, io::FileMode::kCreate);
    f.set_attr("format", "guard-rollouts");
    for (int i = 0; i < 3; ++i) {
      auto g = f.create_group("data/ep_0000" + std::to_string(i));
      g.set_attr("task_id", i);
      g.set_attr("success", i == 1 ? 1 : 0);
      const int T = 4 + i;
      std::vector<double> feat(static_cast<std::size_t>(T) * 7);
      for (int t = 0; t < T; ++t) {
        feat[t * 7] = 0.5 * t + i;
        feat[t * 7 + 5] = t < 2 ? 1.0 : 0.0;
      }
      g.write<double>("guard/kv_top_10/features", feat, {T, 7});
      std::vector<float> emb(static_cast<std::size_t>(T) * 2 * 3, 0.25f * i);
      g.write<float>("baselines/pre_velocity", emb, {T, 2, 3});
      if (i != 2) g.mark_complete();  // the last one was in flight
    }
  }
  const auto s = read_rollout_stream(path);
  ASSERT_EQ(s.size(), 2u);
  EXPECT_EQ(s.episodes[0].id, "ep_00000");
  EXPECT_TRUE(s.episodes[0].failed);
  EXPECT_FALSE(s.episodes[1].failed);
  EXPECT_EQ(s.episodes[1].task_id, 1);
  EXPECT_EQ(s.episodes[1].length(), 5u);
  EXPECT_FLOAT_EQ(s.episodes[1].at(3, 0), 2.5f);
  EXPECT_EQ(s.episodes[1].calib, (std::vector<uint8_t>{1, 1, 0, 0, 0}));
  RolloutStreamOptions o;
  o.dataset = "baselines/pre_velocity";  // (T, 2, 3) -> F = 6, calibration from the GUARD stream
  const auto b = read_rollout_stream(path, o);
  EXPECT_EQ(b.n_features(), 6);
  EXPECT_FLOAT_EQ(b.episodes[1].at(0, 5), 0.25f);
  EXPECT_EQ(b.episodes[0].calib, (std::vector<uint8_t>{1, 1, 0, 0}));
  o.dataset = "guard/none";
  try {
    read_rollout_stream(path, o);
    FAIL();
  } catch (const std::exception& e) {
    EXPECT_NE(std::string(e.what()).find("episode 'ep_00000', field guard/none: missing"), std::string::npos) << e.what();
  }
  o.skip_incomplete = false;
  o.dataset = "guard/kv_top_10/features";
  EXPECT_THROW(read_rollout_stream(path, o), std::runtime_error);
}

}  // namespace
}  // namespace guard
