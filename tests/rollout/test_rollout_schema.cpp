// Tests of the rollout-file checker (rollout/rollout_schema.h,
// docs/rollout-format.md): a good file passes with the right summary, and each
// kind of defect (missing dataset, wrong dtype, wrong rank or shape, missing
// attribute, task ids of two types, a bad version, non-finite values, step
// shapes that differ between episodes) is one line naming the file, the
// path, what was expected and what was found.
#include <gtest/gtest.h>
#include <hdf5.h>
#include <unistd.h>

#include <algorithm>
#include <filesystem>
#include <fstream>
#include <functional>
#include <limits>
#include <string>
#include <vector>

#include "guard/baselines/failure_scorer.h"
#include "guard/eval/rollout_dataset.h"
#include "guard/io/hdf5.h"
#include "guard/io/record_store.h"
#include "guard/rollout/rollout_schema.h"
#include "guard/testing/synthetic_rollouts.h"
#include "guard_test_config.h"

namespace fs = std::filesystem;
using guard::io::FileMode;
using guard::io::Hdf5File;
using guard::io::Hdf5Group;
using guard::rollout::check_rollout_file;
using guard::rollout::RolloutCheckOptions;

namespace {

// One folder per process: ctest runs each test in its own process, possibly two at once.
// (removed when the process ends).
std::string tmp_path(const std::string& name) {
  static const struct Folder {
    fs::path dir = fs::path(GUARD_BINARY_DIR) / "test_tmp" / ("rollout_schema_" + std::to_string(::getpid()));
    Folder() { fs::create_directories(dir); }
    ~Folder() {
      std::error_code ec;
      fs::remove_all(dir, ec);
    }
  } folder;
  return (folder.dir / name).string();
}

// 2 tasks x 3 episodes, T in [5, 6] (the synthetic writer: B = 4, H = 5, E = 8, K = 2, W = 6, N = 12).
const std::string& good_file() {
  static const std::string path = [] {
    const std::string p = tmp_path("good.h5");
    guard::eval::SyntheticRolloutConfig c;
    c.n_tasks = 2;
    c.episodes_per_task = 3;
    c.min_chunks = 5;
    c.max_chunks = 6;
    c.seed = 3;
    guard::eval::write_synthetic_rollouts(p, c);
    return p;
  }();
  return path;
}

// A copy of the good file with `edit` applied; the checker's error ("" when it passes).
std::string error_after(const std::string& name, const std::function<void(Hdf5File&)>& edit,
                        const RolloutCheckOptions& options = {}) {
  const std::string p = tmp_path(name + ".h5");
  fs::copy_file(good_file(), p, fs::copy_options::overwrite_existing);
  {
    auto f = Hdf5File::open(p, FileMode::kReadWrite);
    edit(f);
    f.close();
  }
  try {
    check_rollout_file(p, options);
  } catch (const std::exception& e) {
    const std::string msg = e.what();
    EXPECT_EQ(msg.find('\n'), std::string::npos) << msg;
    const std::string prefix = p + ": ";
    EXPECT_EQ(msg.rfind(prefix, 0), 0u) << msg;
    return msg.rfind(prefix, 0) == 0 ? msg.substr(prefix.size()) : msg;
  }
  return "";
}

Hdf5Group ep0(Hdf5File& f) { return f.open_group("data/ep_00000"); }

}  // namespace

TEST(RolloutSchema, GoodFilePassesWithItsSummary) {
  const auto s = check_rollout_file(good_file());
  EXPECT_EQ(s.version, 2);
  EXPECT_EQ(s.episodes, 6);
  EXPECT_EQ(s.skipped, 0);
  ASSERT_EQ(s.tasks.size(), 2u);
  EXPECT_EQ(s.tasks[0].name, "task_0");
  EXPECT_EQ(s.tasks[1].task_id, 1);
  EXPECT_EQ(s.tasks[0].episodes + s.tasks[1].episodes, 6);
  // the outcomes agree with the reader guard evaluate uses
  const auto data = guard::eval::read_rollout_dataset(good_file());
  int failed = 0;
  for (const auto& r : data.set.rollouts) failed += r.failed ? 1 : 0;
  EXPECT_EQ(s.successes, 6 - failed);
  EXPECT_EQ(s.variants, data.variants);
  EXPECT_TRUE(s.baselines);
  EXPECT_EQ(s.embed_dim, 8);
  EXPECT_EQ(s.flow_steps, 2);
  EXPECT_EQ(s.expert_width, 6);
  EXPECT_EQ(s.n_samples, 4);
  EXPECT_EQ(s.horizon, 5);
  EXPECT_EQ(s.methods, guard::rollout::rollout_check_methods());
  EXPECT_TRUE(s.unfed.empty());
  const std::string text = s.text();
  EXPECT_NE(text.find("episodes: 6 (" + std::to_string(6 - failed) + " successes, " + std::to_string(failed) + " failures)"),
            std::string::npos) << text;
  EXPECT_NE(text.find("methods it can feed: safe_mlp, safe_lstm,"), std::string::npos) << text;
}

// The checker's method table is guard evaluate's: every scorer and reference row, nothing else.
TEST(RolloutSchema, MethodsAreGuardEvaluates) {
  auto known = guard::baselines::scorer_methods();
  for (const auto& m : guard::baselines::reference_methods()) known.push_back(m);
  auto mine = guard::rollout::rollout_check_methods();
  std::sort(known.begin(), known.end());
  std::sort(mine.begin(), mine.end());
  EXPECT_EQ(mine, known);
  RolloutCheckOptions o;
  o.methods = {"guard", "saf"};
  EXPECT_THROW(check_rollout_file(good_file(), o), std::invalid_argument);
}

TEST(RolloutSchema, MissingDatasetIsNamed) {
  EXPECT_EQ(error_after("missing_features", [](Hdf5File& f) { ep0(f).remove("guard/kv_top_10/features"); }),
            "/data/ep_00000/guard/kv_top_10/features: expected a float64 dataset of shape (T, 7) with T = " +
                std::to_string(Hdf5File::open(good_file(), FileMode::kReadOnly).open_group("data/ep_00000").attr_int64("n_chunks")) +
                " (@n_chunks) ([S,B,E,G,theta,c,b]), found nothing (missing)");
  EXPECT_EQ(error_after("missing_tcp", [](Hdf5File& f) { ep0(f).remove("baselines/tcp"); }).substr(0, 80),
            std::string("/data/ep_00000/baselines/tcp: expected a float32 dataset of shape (T, 3) with T = ").substr(0, 80));
}

TEST(RolloutSchema, WrongDtypeRankAndShapeAreNamed) {
  const auto T = Hdf5File::open(good_file(), FileMode::kReadOnly).open_group("data/ep_00000").attr_int64("n_chunks");
  const std::string t = std::to_string(T);
  // float32 features (h5py's default for np.float32 arrays)
  EXPECT_EQ(error_after("dtype",
                        [&](Hdf5File& f) {
                          auto g = ep0(f);
                          g.remove("guard/kv_top_10/features");
                          g.write("guard/kv_top_10/features", std::vector<float>(T * 7, 0.f), {T, 7});
                        }),
            "/data/ep_00000/guard/kv_top_10/features: expected a float64 dataset of shape (T, 7) with T = " + t +
                " (@n_chunks) ([S,B,E,G,theta,c,b]), found dtype float32");
  // rank: (T * 7,) instead of (T, 7)
  EXPECT_EQ(error_after("rank",
                        [&](Hdf5File& f) {
                          auto g = ep0(f);
                          g.remove("guard/kv_top_10/features");
                          g.write("guard/kv_top_10/features", std::vector<double>(T * 7, 0.0), {T * 7});
                        }),
            "/data/ep_00000/guard/kv_top_10/features: expected a float64 dataset of shape (T, 7) with T = " + t +
                " (@n_chunks) ([S,B,E,G,theta,c,b]), found shape (" + std::to_string(T * 7) + ",)");
  // shape: one row short of n_chunks
  EXPECT_EQ(error_after("shape",
                        [&](Hdf5File& f) {
                          auto g = ep0(f);
                          g.remove("timing_ms");
                          g.write("timing_ms", std::vector<double>((T - 1) * 5, 1.0), {T - 1, 5});
                        }),
            "/data/ep_00000/timing_ms: expected a float64 dataset of shape (T, 5) with T = " + t +
                " (@n_chunks) (stage timings: sim, encode, sample_saliency, probe, baselines), found shape (" +
                std::to_string(T - 1) + ", 5)");
  // a sampled-chunk horizon that is not the executed chunk's
  const auto e = error_after("horizon", [&](Hdf5File& f) {
    auto g = ep0(f);
    g.remove("baselines/sampled_chunks");
    g.write("baselines/sampled_chunks", std::vector<float>(T * 4 * 6 * 4, 0.f), {T, 4, 6, 4});
  });
  EXPECT_EQ(e, "/data/ep_00000/baselines/sampled_chunks: expected a float32 dataset of shape (T, B, H, 4) with T = " + t +
                   " (@n_chunks), H = 5 (baselines/executed_chunk) (extra chunks from independent noise; present, so "
                   "checked), found shape (" + t + ", 4, 6, 4)");
}

TEST(RolloutSchema, MissingAttributeIsNamed) {
  EXPECT_EQ(error_after("no_success", [](Hdf5File& f) { ep0(f).remove_attr("success"); }),
            "/data/ep_00000/@success: expected an integer attribute (1 = success, 0 = failure), found none (missing)");
  EXPECT_EQ(error_after("success_2", [](Hdf5File& f) { ep0(f).set_attr("success", 2); }),
            "/data/ep_00000/@success: expected an integer in [0, 1] (1 = success, 0 = failure), found 2");
  EXPECT_EQ(error_after("no_variants", [](Hdf5File& f) { ep0(f).open_group("guard").remove_attr("variants"); }),
            "/data/ep_00000/guard/@variants: expected a string attribute (the probe variants, a comma list in recorded "
            "order), found none (missing)");
  EXPECT_EQ(error_after("no_format", [](Hdf5File& f) { f.remove_attr("format"); }),
            "/@format: expected the string \"guard-rollouts\" (the file type), found none (missing)");
  // the default variant must be recorded
  EXPECT_EQ(error_after("no_default", [](Hdf5File& f) { ep0(f).open_group("guard").set_attr("variants", "kv_top_30"); }),
            "/data/ep_00000/guard/@variants: expected a list that includes \"kv_top_10\" (the variant behind GUARD's "
            "stream), found \"kv_top_30\"");
  // a features "columns" attribute in another order
  EXPECT_EQ(error_after("columns",
                        [](Hdf5File& f) {
                          ep0(f).open_dataset("guard/kv_top_10/features").set_attr("columns", "S,E,B,G,theta,c,b");
                        }),
            "/data/ep_00000/guard/kv_top_10/features/@columns: expected \"S,B,E,G,theta,c,b\" (the columns in this "
            "order), found \"S,E,B,G,theta,c,b\"");
}

TEST(RolloutSchema, TaskIdsAreOfOneType) {
  // the second episode (data/ep_00001) with its task id as a string
  EXPECT_EQ(error_after("mixed_ids", [](Hdf5File& f) { f.open_group("data/ep_00001").set_attr("task_id", "task_0"); }),
            "/data/ep_00001/@task_id: expected an integer like the task_id of /data/ep_00000 (task ids are of one "
            "type: integer task indices), found the string \"task_0\"");
  // every task id a string: the first one is named
  EXPECT_EQ(error_after("string_ids",
                        [](Hdf5File& f) {
                          for (const auto& n : f.open_group("data").list_groups())
                            f.open_group("data/" + n).set_attr("task_id", "t");
                        }),
            "/data/ep_00000/@task_id: expected an integer task index (task ids are of one type: integers; the name "
            "goes in task_name), found the string \"t\"");
  // a float task id
  EXPECT_EQ(error_after("float_id", [](Hdf5File& f) { f.open_group("data/ep_00001").set_attr("task_id", 0.0); }),
            "/data/ep_00001/@task_id: expected an integer like the task_id of /data/ep_00000 (task ids are of one "
            "type: integer task indices), found the float 0");
  // one id, two names
  EXPECT_EQ(error_after("two_names", [](Hdf5File& f) { f.open_group("data/ep_00001").set_attr("task_name", "other"); }),
            "/data/ep_00001/@task_name: expected \"task_0\", the task_name of task_id 0 in /data/ep_00000 (one name per "
            "task id), found \"other\"");
}

TEST(RolloutSchema, VersionIsChecked) {
  EXPECT_EQ(error_after("v3", [](Hdf5File& f) { f.set_attr("version", 3); }),
            "/@version: expected a schema version this guard reads (1 or 2), found 3");
  EXPECT_EQ(error_after("v_missing", [](Hdf5File& f) { f.remove_attr("version"); }),
            "/@version: expected the integer schema version 2, found none (missing)");
  EXPECT_EQ(error_after("v_string", [](Hdf5File& f) { f.set_attr("version", "2"); }),
            "/@version: expected an integer attribute (the schema version), found the string \"2\"");
  // version 1 (no fingerprint) is still read
  EXPECT_EQ(error_after("v1", [](Hdf5File& f) { f.set_attr("version", 1); }), "");
}

TEST(RolloutSchema, ValuesTheDetectorsRefuse) {
  const auto T = Hdf5File::open(good_file(), FileMode::kReadOnly).open_group("data/ep_00000").attr_int64("n_chunks");
  EXPECT_EQ(error_after("nan",
                        [&](Hdf5File& f) {
                          auto g = ep0(f);
                          auto x = g.read<double>("guard/kv_top_10/features").data;
                          x[7 * 2 + 1] = std::numeric_limits<double>::quiet_NaN();
                          g.remove("guard/kv_top_10/features");
                          g.write("guard/kv_top_10/features", x, {T, 7});
                        }),
            "/data/ep_00000/guard/kv_top_10/features: expected finite values (the detectors refuse NaN/Inf), found NaN "
            "at [2, 1]");
  EXPECT_EQ(error_after("kinds",
                        [](Hdf5File& f) {
                          auto g = ep0(f);
                          auto k = g.read<std::uint8_t>("guard/kinds").data;
                          k[4] = 7;
                          g.remove("guard/kinds");
                          g.write("guard/kinds", k);
                        }),
            "/data/ep_00000/guard/kinds: expected token kinds 0 visual, 1 language, 2 other, 3 padding, found 7 at [4]");
  // an embedding width that differs from the first episode's
  const auto T1 = Hdf5File::open(good_file(), FileMode::kReadOnly).open_group("data/ep_00001").attr_int64("n_chunks");
  EXPECT_EQ(error_after("width",
                        [&](Hdf5File& f) {
                          auto g = f.open_group("data/ep_00001");
                          g.remove("baselines/prefix_embedding");
                          g.write("baselines/prefix_embedding", std::vector<float>(T1 * 9, 0.f), {T1, 9});
                        }),
            "/data/ep_00001/baselines/prefix_embedding: expected shape (" + std::to_string(T1) +
                ", 8), the step shape of /data/ep_00000 (steps have one shape in every episode), found shape (" +
                std::to_string(T1) + ", 9)");
}

// A file without the baselines' inputs still feeds GUARD and the reference rows, and says
// why it cannot feed the others; asking for one of them is the missing dataset, named.
TEST(RolloutSchema, MethodsTheFileCanFeed) {
  const std::string p = tmp_path("guard_only.h5");
  fs::copy_file(good_file(), p, fs::copy_options::overwrite_existing);
  {
    auto f = Hdf5File::open(p, FileMode::kReadWrite);
    for (const auto& n : f.open_group("data").list_groups())
      for (const char* d : {"prefix_embedding", "pre_velocity", "sampled_chunks", "sampled_ee", "executed_chunk"})
        f.open_group("data/" + n + "/baselines").remove(d);
  }
  const auto s = check_rollout_file(p);
  EXPECT_EQ(s.methods, (std::vector<std::string>{"guard", "chance", "length"}));
  EXPECT_EQ(s.unfed.at("safe_mlp"), "no baselines' inputs (/data/ep_00000/baselines/prefix_embedding is missing)");
  RolloutCheckOptions o;
  o.methods = {"guard", "stac"};
  try {
    check_rollout_file(p, o);
    ADD_FAILURE() << "no error";
  } catch (const guard::rollout::RolloutSchemaError& e) {
    EXPECT_EQ(std::string(e.what()),
              p + ": /data/ep_00000/baselines/prefix_embedding: expected a float32 dataset of shape (T, E) with T = " +
                  std::to_string(Hdf5File::open(p, FileMode::kReadOnly).open_group("data/ep_00000").attr_int64("n_chunks")) +
                  " (@n_chunks) (pooled prefix embedding; needed by --methods), found nothing (missing)");
  }
  o.methods = {"guard", "length"};
  EXPECT_NO_THROW(check_rollout_file(p, o));
  // and guard evaluate's reader agrees: GUARD's streams read, the baselines' do not
  guard::eval::DatasetOptions d;
  d.baselines = false;
  EXPECT_NO_THROW(guard::eval::read_rollout_dataset(p, d));
  EXPECT_THROW(guard::eval::read_rollout_dataset(p), std::exception);
}

// Files that are not rollout files at all.
TEST(RolloutSchema, NotARolloutFile) {
  const std::string p = tmp_path("not_hdf5.h5");
  { std::ofstream(p) << "hello"; }
  EXPECT_THROW(check_rollout_file(p), guard::io::Hdf5Error);
  EXPECT_EQ(error_after("no_data", [](Hdf5File& f) { f.remove("data"); }),
            "/data: expected a group of episodes /data/ep_<index, 5 digits>, found nothing (missing)");
  // episodes without the complete marker are not episodes
  EXPECT_EQ(error_after("incomplete",
                        [](Hdf5File& f) {
                          for (const auto& n : f.open_group("data").list_groups()) f.open_group("data/" + n).remove_attr("complete");
                        }),
            "/data: expected at least one complete episode (a group ep_<index> with the attribute complete = 1), found "
            "none (6 ep_* groups without complete = 1)");
}

// Baseline inputs recorded at zero width (a writer without the policy's features) cannot feed
// the methods that read them: the summary says so, and --methods naming one is an error.
TEST(RolloutSchema, ZeroWidthBaselineInputsFeedNoBaseline) {
  auto zero_embedding = [](Hdf5File& f) {
    auto data = f.open_group("data");
    for (const auto& name : guard::io::list_records(data, "ep_")) {
      auto g = data.open_group(name + "/baselines");
      const auto T = static_cast<std::int64_t>(data.open_group(name).attr_int64("n_chunks"));
      H5Ldelete(static_cast<hid_t>(g.id()), "prefix_embedding", H5P_DEFAULT);
      g.write("prefix_embedding", std::vector<float>{}, {T, 0});
    }
  };
  const std::string p = tmp_path("zero_width.h5");
  fs::copy_file(good_file(), p, fs::copy_options::overwrite_existing);
  {
    auto f = Hdf5File::open(p, FileMode::kReadWrite);
    zero_embedding(f);
    f.close();
  }
  const auto s = check_rollout_file(p);
  for (const char* m : {"knn_cosine", "knn_euclidean", "mahalanobis", "pca_kmeans", "logpzo", "fiper"}) {
    ASSERT_TRUE(s.unfed.count(m)) << m;
    EXPECT_NE(s.unfed.at(m).find("zero-width baselines/prefix_embedding (E = 0"), std::string::npos) << s.unfed.at(m);
  }
  EXPECT_EQ(s.unfed.count("safe_mlp"), 0u);  // it reads pre_velocity, which is there
  RolloutCheckOptions want;
  want.methods = {"guard", "knn_cosine"};
  EXPECT_EQ(error_after("zero_width_wanted", zero_embedding, want),
            "--methods knn_cosine: expected a file that feeds it, found zero-width baselines/prefix_embedding (E = 0: "
            "recorded without the policy's features)");
}
