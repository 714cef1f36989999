// HDF5 wrapper: round trips of every dtype and rank, attributes, groups by
// path, appends, error messages, and an independent read through h5py.
#include <gtest/gtest.h>
#include <hdf5.h>

#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <numeric>
#include <string>
#include <thread>
#include <utility>
#include <vector>

#include "guard/io/hdf5.h"
#include "guard_test_config.h"
#include "scratch_dir.h"

namespace fs = std::filesystem;
using namespace guard::io;

namespace {

std::string temp_file(const std::string& name) {
  const fs::path p = guard::testing::scratch_dir("guard_test_io_") / name;
  fs::remove(p);
  return p.string();
}

// Expects fn to throw Hdf5Error whose message contains every fragment.
template <class Fn>
void expect_error(Fn fn, std::initializer_list<const char*> fragments) {
  try {
    fn();
    ADD_FAILURE() << "expected Hdf5Error";
  } catch (const Hdf5Error& e) {
    const std::string msg = e.what();
    for (const char* f : fragments) EXPECT_NE(msg.find(f), std::string::npos) << "missing '" << f << "' in: " << msg;
    EXPECT_EQ(msg.find('\n'), std::string::npos) << "message should be one line: " << msg;
  }
}

}  // namespace

TEST(Hdf5, RoundTripEveryDtypeAndRank) {
  const std::string fn = temp_file("roundtrip.h5");
  std::vector<float> f32(2 * 3 * 4);
  std::iota(f32.begin(), f32.end(), -3.5f);
  std::vector<double> f64 = {1e-300, -2.5, 3.0e300};
  std::vector<std::int32_t> i32 = {-2147483647 - 1, 0, 2147483647, 7};
  std::vector<std::int64_t> i64 = {-(std::int64_t{1} << 62), 42};
  std::vector<std::uint8_t> u8(5 * 4 * 4 * 3);
  for (std::size_t i = 0; i < u8.size(); ++i) u8[i] = static_cast<std::uint8_t>((i * 37) & 0xff);
  {
    Hdf5File f = Hdf5File::open(fn, FileMode::kCreate);
    f.write("a/b/f32", f32, {2, 3, 4});
    f.write("f64", f64);
    f.write("i32", i32, {2, 2});
    Hdf5Group g = f.create_group("grp/sub");
    g.write("i64", i64);
    DatasetOptions opt;
    opt.gzip_level = 4;
    g.write("img", u8, {5, 4, 4, 3}, opt);
    std::int64_t scalar = 9;
    f.write("scalar", &scalar, {});
    f.write("empty", std::vector<float>{}, {0, 3});
    f.close();
  }
  Hdf5File f = Hdf5File::open(fn, FileMode::kReadOnly);
  auto a = f.read<float>("/a/b/f32");
  EXPECT_EQ(a.shape, (std::vector<std::int64_t>{2, 3, 4}));
  EXPECT_EQ(a.data, f32);
  EXPECT_EQ(f.read<double>("f64").data, f64);
  auto b = f.read<std::int32_t>("i32");
  EXPECT_EQ(b.shape, (std::vector<std::int64_t>{2, 2}));
  EXPECT_EQ(b.data, i32);
  Hdf5Group g = f.open_group("grp/sub");
  EXPECT_EQ(g.path(), "/grp/sub");
  EXPECT_EQ(g.read<std::int64_t>("i64").data, i64);
  auto img = g.read<std::uint8_t>("img");
  EXPECT_EQ(img.shape, (std::vector<std::int64_t>{5, 4, 4, 3}));
  EXPECT_EQ(img.data, u8);
  auto rows = g.open_dataset("img").read_rows<std::uint8_t>(2, 2);
  EXPECT_EQ(rows.shape, (std::vector<std::int64_t>{2, 4, 4, 3}));
  EXPECT_TRUE(std::equal(rows.data.begin(), rows.data.end(), u8.begin() + 2 * 48));
  auto sc = f.read<std::int64_t>("scalar");
  EXPECT_TRUE(sc.shape.empty());
  EXPECT_EQ(sc.data, std::vector<std::int64_t>{9});
  auto e = f.read<float>("empty");
  EXPECT_EQ(e.shape, (std::vector<std::int64_t>{0, 3}));
  EXPECT_TRUE(e.data.empty());
  EXPECT_EQ(f.open_dataset("i32").dtype(), DType::kInt32);
  EXPECT_EQ(g.open_dataset("img").dtype(), DType::kUInt8);
}

TEST(Hdf5, GroupsListingAndRemoval) {
  const std::string fn = temp_file("groups.h5");
  Hdf5File f = Hdf5File::open(fn, FileMode::kCreate);
  f.create_group("data/demo_1");
  f.create_group("data/demo_0");
  f.require_group("data/demo_0");  // exists: opened, not recreated
  f.write("data/x", std::vector<float>{1, 2});
  EXPECT_TRUE(f.exists("data/demo_0"));
  EXPECT_TRUE(f.has_group("/data/demo_1"));
  EXPECT_FALSE(f.has_group("data/x"));
  EXPECT_TRUE(f.has_dataset("data/x"));
  EXPECT_FALSE(f.exists("nope/deeper/still"));
  EXPECT_EQ(f.open_group("data").list_groups(), (std::vector<std::string>{"demo_0", "demo_1"}));
  EXPECT_EQ(f.open_group("data").list_datasets(), std::vector<std::string>{"x"});
  f.remove("data/demo_1");
  EXPECT_FALSE(f.exists("data/demo_1"));
  EXPECT_EQ(f.open_group("data").list_groups(), std::vector<std::string>{"demo_0"});
  expect_error([&] { f.create_group("data/demo_0"); }, {"groups.h5", "/data/demo_0", "already exists"});
}

TEST(Hdf5, AttributesAndCommitMarker) {
  const std::string fn = temp_file("attrs.h5");
  {
    Hdf5File f = Hdf5File::open(fn, FileMode::kCreate);
    Hdf5Group g = f.create_group("ep");
    g.set_attr("instruction", "put the red cube in the basket");
    g.set_attr("seed", std::int64_t{1234567890123});
    g.set_attr("dt", 0.002);
    g.set_attr("seed", std::int64_t{5});  // overwrite
    EXPECT_FALSE(g.is_complete());
    auto d = g.write("actions", std::vector<float>{0.f, 1.f});
    d.set_attr("units", "normalised");
    g.mark_complete();
    f.set_attr("version", 2);
  }
  Hdf5File f = Hdf5File::open(fn, FileMode::kReadOnly);
  Hdf5Group g = f.open_group("ep");
  EXPECT_EQ(g.attr_string("instruction"), "put the red cube in the basket");
  EXPECT_EQ(g.attr_int64("seed"), 5);
  EXPECT_DOUBLE_EQ(g.attr_double("dt"), 0.002);
  EXPECT_DOUBLE_EQ(g.attr_double("seed"), 5.0);  // integers widen to double
  EXPECT_TRUE(g.is_complete());
  EXPECT_EQ(g.attr_names(), (std::vector<std::string>{"complete", "dt", "instruction", "seed"}));
  EXPECT_EQ(g.open_dataset("actions").attr_string("units"), "normalised");
  EXPECT_EQ(f.attr_int64("version"), 2);
  expect_error([&] { g.attr_int64("instruction"); }, {"attrs.h5", "/ep", "instruction", "expected an integer", "string"});
  expect_error([&] { g.attr_string("seed"); }, {"/ep", "expected a string"});
  expect_error([&] { g.attr_double("missing"); }, {"/ep", "missing attribute 'missing'"});
}

TEST(Hdf5, AppendToExtendableDataset) {
  const std::string fn = temp_file("append.h5");
  Hdf5File f = Hdf5File::open(fn, FileMode::kCreate);
  DatasetOptions opt;
  opt.extendable = true;
  auto d = f.write("rows", std::vector<double>{1, 2, 3}, {1, 3}, opt);
  std::vector<double> more = {4, 5, 6, 7, 8, 9};
  d.append(more.data(), {2, 3});
  EXPECT_EQ(d.shape(), (std::vector<std::int64_t>{3, 3}));
  EXPECT_EQ(f.read<double>("rows").data, (std::vector<double>{1, 2, 3, 4, 5, 6, 7, 8, 9}));
  expect_error([&] { d.append(more.data(), {3, 2}); }, {"/rows", "append", "expected rows shaped"});
  float wrong[3] = {0, 0, 0};
  expect_error([&] { d.append(wrong, {1, 3}); }, {"/rows", "float64", "float32"});
  auto fixed = f.write("fixed", std::vector<double>{1, 2, 3}, {1, 3});
  expect_error([&] { fixed.append(more.data(), {1, 3}); }, {"/fixed", "cannot extend"});
}

TEST(Hdf5, ClearErrors) {
  const std::string fn = temp_file("errors.h5");
  {
    Hdf5File f = Hdf5File::open(fn, FileMode::kCreate);
    f.write("x", std::vector<float>{1, 2, 3, 4}, {2, 2});
    f.create_group("g");
  }
  Hdf5File f = Hdf5File::open(fn, FileMode::kReadOnly);
  expect_error([&] { f.read<float>("data/demo_0/actions"); },
               {"errors.h5", "/data/demo_0/actions", "expected a dataset", "does not exist"});
  expect_error([&] { f.read<std::int64_t>("x"); }, {"errors.h5", "/x", "expected dtype int64, found float32"});
  expect_error([&] { f.open_dataset("x", DType::kFloat32, 3); }, {"/x", "expected rank 3, found rank 2", "[2, 2]"});
  expect_error([&] { f.open_dataset("g"); }, {"/g", "expected a dataset, found a group"});
  expect_error([&] { f.open_group("x"); }, {"/x", "expected a group"});
  expect_error([&] { f.open_dataset("x").read_rows<float>(1, 5); }, {"/x", "out of range"});
  expect_error([&] { f.write("y", std::vector<float>{1, 2}); }, {"errors.h5", "/y"});  // read-only file
  Hdf5File w = Hdf5File::open(temp_file("errors2.h5"), FileMode::kCreate);
  expect_error([&] { w.write("z", std::vector<float>{1, 2, 3}, {2, 2}); }, {"/z", "expected 4 elements", "given 3"});
  DatasetOptions bad;
  bad.gzip_level = 11;
  expect_error([&] { w.write("z", std::vector<float>{1, 2}, {2}, bad); }, {"/z", "gzip_level"});

  expect_error([&] { Hdf5File::open(temp_file("does_not_exist.h5"), FileMode::kReadOnly); },
               {"does_not_exist.h5", "does not exist"});
  const std::string junk = temp_file("junk.h5");
  std::ofstream(junk) << "this is not an HDF5 file\n";
  expect_error([&] { Hdf5File::open(junk, FileMode::kReadWrite); }, {"junk.h5", "expected an HDF5 file"});
  expect_error([&] { Hdf5File::open(junk, FileMode::kCreateOrAppend); }, {"junk.h5", "expected an HDF5 file"});
}

TEST(Hdf5, CreateOrAppendKeepsExistingContent) {
  const std::string fn = temp_file("append_mode.h5");
  {
    Hdf5File f = Hdf5File::open(fn, FileMode::kCreateOrAppend);  // creates
    f.write("first", std::vector<std::int32_t>{1});
  }
  {
    Hdf5File f = Hdf5File::open(fn, FileMode::kCreateOrAppend);  // appends
    EXPECT_TRUE(f.has_dataset("first"));
    f.write("second", std::vector<std::int32_t>{2});
    f.flush();
  }
  {
    Hdf5File f = Hdf5File::open(fn, FileMode::kReadOnly);
    EXPECT_EQ(f.list_datasets(), (std::vector<std::string>{"first", "second"}));
    // a second writer on an open file is refused with a clear message, and truncates nothing
    expect_error([&] { Hdf5File::open(fn, FileMode::kCreate); }, {"append_mode.h5", "cannot create", "has the file open"});
    EXPECT_EQ(f.list_datasets(), (std::vector<std::string>{"first", "second"}));
  }
  EXPECT_EQ(Hdf5File::open(fn, FileMode::kReadOnly).list_datasets(), (std::vector<std::string>{"first", "second"}));
  { Hdf5File t = Hdf5File::open(fn, FileMode::kCreate); }  // truncates
  EXPECT_TRUE(Hdf5File::open(fn, FileMode::kReadOnly).list_datasets().empty());
}

// A file another process holds open for writing (h5py here, as a second guard job would) is
// refused with a message that says so, for readers and writers alike; once it lets go it opens.
TEST(Hdf5, FileHeldByAnotherProcessIsNamed) {
  if (std::system(GUARD_SYSTEM_PYTHON " -c 'import h5py' 2>/dev/null") != 0)
    GTEST_SKIP() << "h5py is not installed for " GUARD_SYSTEM_PYTHON;
  const std::string fn = temp_file("held.h5");
  { Hdf5File f = Hdf5File::open(fn, FileMode::kCreate); }
  const std::string held = temp_file("held.flag"), release = temp_file("release.flag");
  const std::string script = temp_file("hold.py");
  std::ofstream(script) << R"(import sys, os, time, h5py
f = h5py.File(sys.argv[1], 'a')
open(sys.argv[2], 'w').close()
for _ in range(300):
    if os.path.exists(sys.argv[3]): break
    time.sleep(0.1)
f.close()
os.remove(sys.argv[2])
)";
  const std::string cmd = std::string(GUARD_SYSTEM_PYTHON) + " " + script + " " + fn + " " + held + " " + release + " &";
  ASSERT_EQ(std::system(cmd.c_str()), 0);
  for (int i = 0; i < 300 && !fs::exists(held); ++i) std::this_thread::sleep_for(std::chrono::milliseconds(100));
  ASSERT_TRUE(fs::exists(held)) << "the holder did not start";
  expect_error([&] { Hdf5File::open(fn, FileMode::kReadOnly); }, {"held.h5", "cannot open", "another process (or another open handle in this one) has the file open"});
  expect_error([&] { Hdf5File::open(fn, FileMode::kCreateOrAppend); }, {"held.h5", "has the file open"});
  std::ofstream(release) << "";
  for (int i = 0; i < 300 && fs::exists(held); ++i) std::this_thread::sleep_for(std::chrono::milliseconds(100));
  ASSERT_FALSE(fs::exists(held)) << "the holder did not let go";
  EXPECT_TRUE(Hdf5File::open(fn, FileMode::kReadWrite).list_datasets().empty());
}

// An independent reader (h5py through Debian's python3) sees the same values,
// dtypes, shapes and attributes.
TEST(Hdf5, ReadableByH5py) {
  if (std::system(GUARD_SYSTEM_PYTHON " -c 'import h5py' 2>/dev/null") != 0)
    GTEST_SKIP() << "h5py is not installed for " GUARD_SYSTEM_PYTHON;
  const std::string fn = temp_file("h5py.h5");
  {
    Hdf5File f = Hdf5File::open(fn, FileMode::kCreate);
    Hdf5Group g = f.create_group("data/demo_0");
    std::vector<std::uint8_t> img(2 * 4 * 4 * 3);
    for (std::size_t i = 0; i < img.size(); ++i) img[i] = static_cast<std::uint8_t>(i);
    DatasetOptions opt;
    opt.gzip_level = 1;
    g.write("obs/agentview_rgb", img, {2, 4, 4, 3}, opt);
    g.write("actions", std::vector<float>{0.5f, -1.f, 0.25f, 1.f}, {1, 4});
    g.write("dones", std::vector<std::int64_t>{1});
    g.set_attr("instruction", "stack the red cube on the blue cube");
    g.set_attr("seed", std::int64_t{77});
    g.set_attr("dt", 0.05);
    g.mark_complete();
  }
  const std::string script = temp_file("check.py");
  std::ofstream(script) << R"(import sys, h5py, numpy as np
f = h5py.File(sys.argv[1], 'r')
g = f['data/demo_0']
img = g['obs/agentview_rgb'][()]
assert img.dtype == np.uint8 and img.shape == (2, 4, 4, 3), (img.dtype, img.shape)
assert (img.reshape(-1) == np.arange(96, dtype=np.uint8)).all()
a = g['actions'][()]
assert a.dtype == np.float32 and a.tolist() == [[0.5, -1.0, 0.25, 1.0]], a
assert g['dones'].dtype == np.int64
ins = g.attrs['instruction']
ins = ins.decode() if isinstance(ins, bytes) else ins
assert ins == 'stack the red cube on the blue cube', ins
assert int(g.attrs['seed']) == 77 and abs(float(g.attrs['dt']) - 0.05) < 1e-15
assert int(g.attrs['complete']) == 1
print('ok')
)";
  const std::string cmd = std::string(GUARD_SYSTEM_PYTHON) + " " + script + " " + fn;
  EXPECT_EQ(std::system(cmd.c_str()), 0) << cmd;
}

// The reverse direction: a file written by h5py is read by the wrapper.
TEST(Hdf5, ReadsFilesWrittenByH5py) {
  if (std::system(GUARD_SYSTEM_PYTHON " -c 'import h5py' 2>/dev/null") != 0)
    GTEST_SKIP() << "h5py is not installed for " GUARD_SYSTEM_PYTHON;
  const std::string fn = temp_file("from_h5py.h5");
  const std::string cmd = std::string(GUARD_SYSTEM_PYTHON) +
                          " -c \"import h5py, numpy as np; f = h5py.File('" + fn +
                          "', 'w'); d = f.create_dataset('m', data=np.arange(6, dtype=np.float64).reshape(2, 3)); "
                          "d.attrs['name'] = 'six'; d.attrs['fixed'] = np.string_('bytes'); d.attrs['n'] = np.int32(3); "
                          "f.create_dataset('u16', data=np.zeros(2, dtype=np.uint16))\"";
  ASSERT_EQ(std::system(cmd.c_str()), 0) << cmd;
  Hdf5File f = Hdf5File::open(fn, FileMode::kReadOnly);
  auto m = f.read<double>("m");
  EXPECT_EQ(m.shape, (std::vector<std::int64_t>{2, 3}));
  EXPECT_EQ(m.data, (std::vector<double>{0, 1, 2, 3, 4, 5}));
  Hdf5Dataset d = f.open_dataset("m");
  EXPECT_EQ(d.attr_string("name"), "six");
  EXPECT_EQ(d.attr_string("fixed"), "bytes");
  EXPECT_EQ(d.attr_int64("n"), 3);
  expect_error([&] { f.open_dataset("u16").dtype(); }, {"/u16", "expected one of", "integer of 2 bytes"});
}

// A chunked dataset can declare any extent in a file of a few KB (nothing written, no
// chunk allocated): reading it is refused before anything is allocated, naming the dataset
// (it allocated 4 GiB, or threw std::length_error, before; found by fuzz_rollout_reader).
// A shape whose element count overflows is refused too (it wrapped to a small count).
TEST(Hdf5, SparseHugeDatasetsAreRefusedBeforeAllocating) {
  const std::string fn = temp_file("sparse.h5");
  {
    Hdf5File f = Hdf5File::open(fn, FileMode::kCreate);
    for (const auto& [name, dims] : std::vector<std::pair<std::string, std::vector<hsize_t>>>{
             {"huge", {1u << 20, 1u << 20}}, {"overflow", {1ull << 40, 1ull << 40}}}) {
      const hid_t space = H5Screate_simple(2, dims.data(), nullptr);
      const hid_t dcpl = H5Pcreate(H5P_DATASET_CREATE);
      const hsize_t chunk[2] = {16, 16};
      H5Pset_chunk(dcpl, 2, chunk);
      const hid_t ds = H5Dcreate2(static_cast<hid_t>(f.id()), name.c_str(), H5T_NATIVE_FLOAT, space, H5P_DEFAULT, dcpl, H5P_DEFAULT);
      ASSERT_GE(ds, 0);
      H5Dclose(ds);
      H5Pclose(dcpl);
      H5Sclose(space);
    }
    f.write("small", std::vector<float>{1, 2, 3});
  }
  EXPECT_LT(fs::file_size(fn), 64u * 1024);
  Hdf5File f = Hdf5File::open(fn, FileMode::kReadOnly);
  expect_error([&] { f.read<float>("huge"); }, {"sparse.h5", "/huge", "declares shape [1048576, 1048576]", "but stores 0 bytes"});
  expect_error([&] { f.open_dataset("huge").read_rows<float>(0, 1); }, {"/huge", "declares shape"});
  expect_error([&] { f.read<float>("overflow"); }, {"/overflow", "more elements than a size_t holds"});
  EXPECT_EQ(f.read<float>("small").data, (std::vector<float>{1, 2, 3}));
  EXPECT_THROW(Hdf5Dataset::element_count({1ll << 40, 1ll << 40}), Hdf5Error);
  EXPECT_EQ(Hdf5Dataset::element_count({1ll << 40, 0, 1ll << 40}), 0u);
}
