// Crash-consistent records: a child process is killed at every pwrite of an
// append (fault injection below HDF5: this binary's pwrite replaces libc's for
// libhdf5, optionally writing half the buffer first, a torn write), then the
// parent sweeps and appends again as a resuming writer would. Every complete
// record must survive with its content, none may be duplicated, and the file
// must stay appendable.
#include <gtest/gtest.h>

#include <atomic>
#include <filesystem>
#include <fstream>
#include <iostream>
#include <numeric>
#include <string>

#include "fault_injection.h"
#include "guard/io/record_store.h"
#include "scratch_dir.h"

namespace fs = std::filesystem;
using namespace guard::io;

namespace {

std::string temp_dir() {
  return guard::testing::scratch_dir("guard_test_records_").string();
}

// Record i: a few datasets of distinct sizes and attributes, as an episode has.
void fill_record(Hdf5Group& g, int i) {
  std::vector<double> features(static_cast<std::size_t>(40 + 7 * i) * 7);
  std::iota(features.begin(), features.end(), 1000.0 * i);
  g.write("guard/kv_top_10/features", features, {static_cast<std::int64_t>(features.size() / 7), 7});
  std::vector<float> saliency(static_cast<std::size_t>(300 + 11 * i), static_cast<float>(i));
  g.write("saliency", saliency);
  std::vector<std::uint8_t> frames(static_cast<std::size_t>(5000 + 97 * i), static_cast<std::uint8_t>(i));
  DatasetOptions gz;
  gz.gzip_level = 4;
  gz.chunk = {1024};
  g.write("frames", frames, {static_cast<std::int64_t>(frames.size())}, gz);
  g.set_attr("global_index", i);
  g.set_attr("task_name", "task_" + std::to_string(i % 3));
}

std::string record_name(int i) {
  char buf[16];
  std::snprintf(buf, sizeof buf, "ep_%05d", i);
  return buf;
}

// One writer session as the rollout runner does it: open, append, close.
void append_session(const std::string& fn, int i) {
  Hdf5File f = Hdf5File::open(fn, FileMode::kCreateOrAppend);
  Hdf5Group data = f.require_group("data");
  append_record(data, record_name(i), [&](Hdf5Group& g) { fill_record(g, i); });
  f.close();
}

// A resuming writer's first session: sweep, close.
SweepReport sweep_session(const std::string& fn) {
  Hdf5File f = Hdf5File::open(fn, FileMode::kReadWrite);
  Hdf5Group data = f.require_group("data");
  SweepReport r = sweep_incomplete(data);
  f.close();
  return r;
}

// Every record 0..n-1 is listed once, complete and with its content.
void expect_records(const std::string& fn, int n, const std::string& context) {
  Hdf5File f = Hdf5File::open(fn, FileMode::kReadOnly);
  Hdf5Group data = f.open_group("data");
  const auto names = list_records(data, "ep_");
  ASSERT_EQ(static_cast<int>(names.size()), n) << context;
  for (int i = 0; i < n; ++i) {
    ASSERT_EQ(names[static_cast<std::size_t>(i)], record_name(i)) << context;
    Hdf5Group g = data.open_group(names[static_cast<std::size_t>(i)]);
    EXPECT_EQ(g.attr_int64("global_index"), i) << context;
    const auto feat = g.read<double>("guard/kv_top_10/features");
    ASSERT_EQ(feat.data.size(), static_cast<std::size_t>(40 + 7 * i) * 7) << context;
    EXPECT_EQ(feat.data.back(), 1000.0 * i + static_cast<double>(feat.data.size() - 1)) << context;
    const auto frames = g.read<std::uint8_t>("frames");
    ASSERT_EQ(frames.data.size(), static_cast<std::size_t>(5000 + 97 * i)) << context;
    EXPECT_EQ(static_cast<int>(frames.data.back()), i) << context;
  }
}

template <class Fn>
int run_killed(long budget, bool torn, Fn fn) {
  return guard::testing::run_killed_at_pwrite(budget, torn, fn);
}

}  // namespace

TEST(RecordStore, AppendRenamesLastAndRefusesDuplicates) {
  const std::string fn = temp_dir() + "/plain.h5";
  fs::remove(fn);
  append_session(fn, 0);
  append_session(fn, 1);
  expect_records(fn, 2, "plain");
  Hdf5File f = Hdf5File::open(fn, FileMode::kReadWrite);
  Hdf5Group data = f.open_group("data");
  EXPECT_EQ(data.list_links(), (std::vector<std::string>{"ep_00000", "ep_00001"}));  // no temporary name left
  EXPECT_THROW(append_record(data, "ep_00001", [](Hdf5Group&) {}), Hdf5Error);
  // a fill that throws leaves nothing behind
  EXPECT_THROW(append_record(data, "ep_00002", [](Hdf5Group& g) { g.set_attr("x", 1); throw Hdf5Error("boom"); }),
               Hdf5Error);
  EXPECT_EQ(data.list_links().size(), 2u);
  // an incomplete group (an older writer's) and a partial name are swept; complete ones stay
  data.create_group("ep_00005").set_attr("global_index", 5);
  data.create_group(std::string(kPartialPrefix) + "ep_00006.0");
  const SweepReport r = sweep_incomplete(data);
  EXPECT_EQ(r.removed, (std::vector<std::string>{"ep_00005", std::string(kPartialPrefix) + "ep_00006.0"}));
  EXPECT_EQ(data.list_links().size(), 2u);
}

// The fault injector itself works: an armed child ends inside the append and the
// count of pwrites of one append is what the sweep below iterates over.
TEST(RecordStore, KilledAtEveryWriteOfAnAppendResumesWithNothingLost) {
  const std::string dir = temp_dir();
  const std::string base = dir + "/base.h5";
  fs::remove(base);
  for (int i = 0; i < 3; ++i) append_session(base, i);
  // pwrites of one append session (record 3)
  long writes = 0;
  {
    const std::string probe = dir + "/probe.h5";
    fs::copy_file(base, probe, fs::copy_options::overwrite_existing);
    const long before = guard::testing::pwrite_calls();
    append_session(probe, 3);
    writes = guard::testing::pwrite_calls() - before;
  }
  ASSERT_GT(writes, 3) << "the interposed pwrite did not see HDF5's writes";
  int killed = 0, stranded = 0;
  for (bool torn : {false, true}) {
    for (long k = 0; k < writes; ++k) {
      const std::string fn = dir + "/killed.h5";
      fs::copy_file(base, fn, fs::copy_options::overwrite_existing);
      const int code = run_killed(k, torn, [&] { append_session(fn, 3); });
      const std::string ctx = "killed at pwrite " + std::to_string(k) + " of " + std::to_string(writes) + (torn ? " (torn)" : "");
      ASSERT_TRUE(code == 77 || code == 0) << ctx << ": child exit " << code;
      killed += code == 77;
      // the resuming writer: sweep, then append what is missing
      SweepReport r;
      ASSERT_NO_THROW(r = sweep_session(fn)) << ctx;
      stranded += static_cast<int>(r.stranded.size());
      bool have3 = false;
      {
        Hdf5File f = Hdf5File::open(fn, FileMode::kReadOnly);
        const auto names = list_records(f.open_group("data"), "ep_");
        have3 = names.size() == 4;
      }
      if (!have3) ASSERT_NO_THROW(append_session(fn, 3)) << ctx;
      ASSERT_NO_THROW(append_session(fn, 4)) << ctx;
      expect_records(fn, 5, ctx);
      if (HasFatalFailure()) return;
    }
  }
  EXPECT_EQ(killed, 2 * writes) << "every armed child should have been killed inside the append";
  EXPECT_EQ(stranded, 0) << "the journal restores the committed file: no torn object should be left to strand";
  EXPECT_FALSE(fs::exists(dir + "/killed.h5.journal")) << "a committed session leaves no journal";
  std::cout << "pwrites per append session (journal included): " << writes << "\n";
}

// The sweep session of a resuming writer (removing an older writer's incomplete
// group) is killed at every pwrite too; the next sweep and append still work.
TEST(RecordStore, KilledWhileSweepingResumes) {
  const std::string dir = temp_dir();
  const std::string base = dir + "/sweep_base.h5";
  fs::remove(base);
  for (int i = 0; i < 2; ++i) append_session(base, i);
  {
    Hdf5File f = Hdf5File::open(base, FileMode::kReadWrite);
    Hdf5Group g = f.open_group("data").create_group("ep_00002");  // no commit marker: an old writer's leftover
    fill_record(g, 2);
    f.close();
  }
  long writes = 0;
  {
    const std::string probe = dir + "/sweep_probe.h5";
    fs::copy_file(base, probe, fs::copy_options::overwrite_existing);
    const long before = guard::testing::pwrite_calls();
    EXPECT_EQ(sweep_session(probe).removed, std::vector<std::string>{"ep_00002"});
    writes = guard::testing::pwrite_calls() - before;
  }
  ASSERT_GT(writes, 0);
  for (long k = 0; k < writes; ++k) {
    const std::string fn = dir + "/sweep_killed.h5";
    fs::copy_file(base, fn, fs::copy_options::overwrite_existing);
    const int code = run_killed(k, /*torn=*/k % 2 == 1, [&] { sweep_session(fn); });
    const std::string ctx = "sweep killed at pwrite " + std::to_string(k) + " of " + std::to_string(writes);
    ASSERT_EQ(code, 77) << ctx;
    ASSERT_NO_THROW(sweep_session(fn)) << ctx;
    ASSERT_NO_THROW(append_session(fn, 2)) << ctx;
    expect_records(fn, 3, ctx);
    if (HasFatalFailure()) return;
  }
}

// A journal left by a killed session is played back by any later open, read-only
// included, so the file reads as it was committed; a journal whose header was torn
// (nothing overwritten yet) is dropped.
TEST(RecordStore, HotJournalIsPlayedBackOnReadOnlyOpen) {
  const std::string dir = temp_dir();
  const std::string fn = dir + "/hot.h5";
  fs::remove(fn);
  append_session(fn, 0);
  // kill late in the second append: its journal holds overwritten metadata
  long writes = 0;
  {
    const std::string probe = dir + "/hot_probe.h5";
    fs::copy_file(fn, probe, fs::copy_options::overwrite_existing);
    const long before = guard::testing::pwrite_calls();
    append_session(probe, 1);
    writes = guard::testing::pwrite_calls() - before;
  }
  ASSERT_EQ(run_killed(writes - 2, false, [&] { append_session(fn, 1); }), 77);
  ASSERT_TRUE(fs::exists(fn + ".journal")) << "the killed session should have left its journal";
  expect_records(fn, 1, "read-only open after the kill");
  EXPECT_FALSE(fs::exists(fn + ".journal"));
  std::ofstream(fn + ".journal") << "GJR";  // torn header
  expect_records(fn, 1, "torn journal header");
  EXPECT_FALSE(fs::exists(fn + ".journal"));
}
