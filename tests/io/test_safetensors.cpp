// Tests of the torch-free safetensors reader/writer: a hand-assembled file,
// round trips, exhaustive 16-bit float conversions, and malformed files.
#include <gtest/gtest.h>
#include <sys/stat.h>

#include <cmath>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <limits>

#include "guard/io/safetensors.h"
#include "guard_test_config.h"
#include "io/nonregular_files.h"

using namespace guard::io;

namespace {

// Bytes of a file with the given header text and data section.
std::vector<std::uint8_t> make_file(const std::string& header, const std::vector<std::uint8_t>& data) {
  std::vector<std::uint8_t> out;
  const std::uint64_t n = header.size();
  for (int i = 0; i < 8; ++i) out.push_back(static_cast<std::uint8_t>(n >> (8 * i)));
  out.insert(out.end(), header.begin(), header.end());
  out.insert(out.end(), data.begin(), data.end());
  return out;
}

std::vector<std::uint8_t> float_bytes(const std::vector<float>& v) {
  std::vector<std::uint8_t> b(v.size() * 4);
  std::memcpy(b.data(), v.data(), b.size());
  return b;
}

std::string error_of(const std::vector<std::uint8_t>& bytes) {
  try {
    parse_safetensors(bytes, "bad.safetensors");
  } catch (const SafetensorsError& e) {
    return e.what();
  }
  return "";
}

std::string tmp_path(const std::string& name) { return std::string(GUARD_BINARY_DIR) + "/" + name; }

}  // namespace

TEST(Safetensors, ReadsAHandAssembledFile) {
  // a: F32 [2, 2] = 1 2 3 4; b: BF16 [3] = 1.0, -2.0, 0.5 (0x3f80, 0xc000, 0x3f00); c: I64 [1] = 7.
  std::vector<std::uint8_t> data = float_bytes({1, 2, 3, 4});
  for (std::uint16_t h : {0x3f80, 0xc000, 0x3f00}) {
    data.push_back(h & 0xff);
    data.push_back(h >> 8);
  }
  const std::int64_t seven = 7;
  const auto* p = reinterpret_cast<const std::uint8_t*>(&seven);
  data.insert(data.end(), p, p + 8);
  const std::string header =
      R"({"__metadata__":{"format":"pt"},"a":{"dtype":"F32","shape":[2,2],"data_offsets":[0,16]},)"
      R"("b":{"dtype":"BF16","shape":[3],"data_offsets":[16,22]},"c":{"dtype":"I64","shape":[1],"data_offsets":[22,30]}})";
  auto st = parse_safetensors(make_file(header, data), "hand");
  ASSERT_EQ(st.tensors.size(), 3u);
  EXPECT_EQ(st.metadata.at("format"), "pt");
  EXPECT_EQ(st.at("a").shape, (std::vector<std::int64_t>{2, 2}));
  EXPECT_EQ(st.at("a").data, (std::vector<float>{1, 2, 3, 4}));
  EXPECT_EQ(st.at("b").dtype, "BF16");
  EXPECT_EQ(st.at("b").data, (std::vector<float>{1.0f, -2.0f, 0.5f}));
  EXPECT_EQ(st.at("c").data, (std::vector<float>{7.0f}));
  EXPECT_THROW(st.at("missing"), SafetensorsError);
}

TEST(Safetensors, RoundTripsThroughAFile) {
  std::map<std::string, StTensor> t;
  t["w"] = {"F32", {2, 3}, {0.1f, -1e-30f, 3.5f, std::numeric_limits<float>::max(), -0.0f, 42.0f}};
  t["h"] = {"BF16", {4}, {1.0f, -3.0f, 0.15625f, 256.0f}};      // exactly representable in BF16
  t["f"] = {"F16", {2}, {65504.0f, 6.103515625e-05f}};           // half max and min normal
  t["i"] = {"I64", {3}, {-5.0f, 0.0f, 123456.0f}};
  t["s"] = {"F32", {}, {2.5f}};                                  // scalar
  t["e"] = {"F32", {0, 4}, {}};                                  // empty
  const std::string path = tmp_path("roundtrip.safetensors");
  write_safetensors(path, t, {{"k", "v"}});
  auto st = read_safetensors(path);
  ASSERT_EQ(st.tensors.size(), t.size());
  for (const auto& kv : t) {
    const auto& got = st.at(kv.first);
    EXPECT_EQ(got.dtype, kv.second.dtype) << kv.first;
    EXPECT_EQ(got.shape, kv.second.shape) << kv.first;
    ASSERT_EQ(got.data.size(), kv.second.data.size()) << kv.first;
    for (std::size_t i = 0; i < got.data.size(); ++i)
      EXPECT_EQ(std::memcmp(&got.data[i], &kv.second.data[i], 4), 0) << kv.first << "[" << i << "]";
  }
  EXPECT_EQ(st.metadata.at("k"), "v");
  std::map<std::string, std::string> meta;
  auto header = read_safetensors_header(path, &meta);
  EXPECT_EQ(header.at("h").dtype, "BF16");
  EXPECT_EQ(header.at("h").end - header.at("h").begin, 8u);
  EXPECT_EQ(meta.at("k"), "v");
  std::remove(path.c_str());
}

TEST(Safetensors, Bf16AndF16ConversionsRoundTripEveryPattern) {
  for (std::uint32_t b = 0; b < 65536; ++b) {
    const auto bits = static_cast<std::uint16_t>(b);
    const float x = bf16_to_float(bits);
    if (!std::isnan(x)) EXPECT_EQ(float_to_bf16(x), bits) << "bf16 " << b;
    const float y = f16_to_float(bits);
    if (!std::isnan(y)) EXPECT_EQ(float_to_f16(y), bits) << "f16 " << b;
    else EXPECT_TRUE(std::isnan(f16_to_float(float_to_f16(y))));
  }
  // Round to nearest even at the halfway points.
  EXPECT_EQ(float_to_bf16(1.0f + std::ldexp(1.0f, -8)), 0x3f80);        // tie -> even (down)
  EXPECT_EQ(float_to_bf16(1.0f + 3 * std::ldexp(1.0f, -8)), 0x3f82);    // tie -> even (up)
  EXPECT_EQ(float_to_f16(1.0f + std::ldexp(1.0f, -11)), 0x3c00);
  EXPECT_EQ(float_to_f16(1.0f + 3 * std::ldexp(1.0f, -11)), 0x3c02);
  EXPECT_EQ(float_to_f16(1e6f), 0x7c00);                                 // overflow -> inf
  EXPECT_EQ(float_to_f16(std::ldexp(1.0f, -24)), 0x0001);                // smallest subnormal
  EXPECT_EQ(f16_to_float(0x3555), 0.333251953125f);
  EXPECT_EQ(bf16_to_float(float_to_bf16(3.14159265f)), 3.140625f);
}

TEST(Safetensors, RejectsMalformedFiles) {
  const auto good_data = float_bytes({1, 2, 3, 4});
  const std::string good = R"({"a":{"dtype":"F32","shape":[4],"data_offsets":[0,16]}})";
  EXPECT_EQ(error_of(make_file(good, good_data)), "");

  // Shorter than the length prefix.
  EXPECT_NE(error_of({1, 2, 3}).find("at least 8"), std::string::npos);
  // Header length larger than the file.
  auto big = make_file(good, good_data);
  big[0] = 0xff;
  big[1] = 0xff;
  EXPECT_NE(error_of(big).find("header length"), std::string::npos);
  // Truncated data section.
  auto cut = make_file(good, good_data);
  cut.resize(cut.size() - 4);
  const std::string e_cut = error_of(cut);
  EXPECT_NE(e_cut.find("tensor 'a'"), std::string::npos) << e_cut;
  EXPECT_NE(e_cut.find("truncated"), std::string::npos) << e_cut;
  // Overlapping offsets.
  const std::string e_ov = error_of(make_file(
      R"({"a":{"dtype":"F32","shape":[2],"data_offsets":[0,8]},"b":{"dtype":"F32","shape":[2],"data_offsets":[4,12]}})",
      good_data));
  EXPECT_NE(e_ov.find("overlap"), std::string::npos) << e_ov;
  // Unknown dtype.
  const std::string e_dt =
      error_of(make_file(R"({"a":{"dtype":"F8_E4M3","shape":[16],"data_offsets":[0,16]}})", good_data));
  EXPECT_NE(e_dt.find("unknown dtype 'F8_E4M3'"), std::string::npos) << e_dt;
  // Shape that does not match the byte range.
  const std::string e_sh = error_of(make_file(R"({"a":{"dtype":"F32","shape":[3],"data_offsets":[0,16]}})", good_data));
  EXPECT_NE(e_sh.find("needs 12 bytes"), std::string::npos) << e_sh;
  // Overflowing shape, negative dim, bad JSON, wrong field types.
  EXPECT_NE(error_of(make_file(R"({"a":{"dtype":"F32","shape":[4294967296,4294967296],"data_offsets":[0,16]}})",
                               good_data)).find("overflow"), std::string::npos);
  EXPECT_NE(error_of(make_file(R"({"a":{"dtype":"F32","shape":[-4],"data_offsets":[0,16]}})", good_data))
                .find("negative"), std::string::npos);
  EXPECT_NE(error_of(make_file(R"({"a":)", good_data)).find("not valid JSON"), std::string::npos);
  EXPECT_NE(error_of(make_file(R"({"a":{"dtype":"F32","shape":[4]}})", good_data)).find("data_offsets"),
            std::string::npos);
  EXPECT_NE(error_of(make_file(R"({"a":{"dtype":"F32","shape":[4],"data_offsets":[16,0]}})", good_data))
                .find("end before"), std::string::npos);
  EXPECT_NE(error_of(make_file(R"({"__metadata__":{"x":1}})", good_data)).find("__metadata__.x"), std::string::npos);
  // Every message names the file.
  EXPECT_EQ(e_ov.rfind("bad.safetensors: ", 0), 0u);
  // A missing file names the path.
  try {
    read_safetensors(tmp_path("does_not_exist.safetensors"));
    FAIL();
  } catch (const SafetensorsError& e) {
    EXPECT_NE(std::string(e.what()).find("does_not_exist.safetensors: cannot open"), std::string::npos);
  }
}

TEST(Safetensors, WriterRejectsInconsistentTensors) {
  std::map<std::string, StTensor> t;
  t["x"] = {"F32", {2, 2}, {1, 2, 3}};
  EXPECT_THROW(serialize_safetensors(t), SafetensorsError);
  t["x"] = {"Q4", {1}, {1}};
  EXPECT_THROW(serialize_safetensors(t), SafetensorsError);
}

TEST(Safetensors, RandomByteFlipsNeverCrash) {
  // Light fuzzing: flipping header bytes yields either a valid parse or a SafetensorsError.
  std::map<std::string, StTensor> t;
  t["a"] = {"F32", {3}, {1, 2, 3}};
  t["b"] = {"BF16", {2, 2}, {1, 2, 3, 4}};
  const auto bytes = serialize_safetensors(t);
  std::uint32_t state = 12345;
  int errors = 0;
  for (int trial = 0; trial < 2000; ++trial) {
    auto b = bytes;
    state = state * 1664525u + 1013904223u;
    const std::size_t pos = state % std::min<std::size_t>(b.size(), 140);
    b[pos] = static_cast<std::uint8_t>(state >> 24);
    try {
      parse_safetensors(b, "fuzz");
    } catch (const SafetensorsError&) {
      ++errors;
    }
  }
  EXPECT_GT(errors, 100);
}

// Empty tensors (no data, so null buffers) round trip through memory and a file
// without passing null to memcpy (UBSan's nonnull-attribute check flagged
// memcpy(nullptr, nullptr, 0) here; this test is what the sanitizer leg runs).
TEST(Safetensors, EmptyTensorsRoundTrip) {
  std::map<std::string, StTensor> t;
  t["a"] = {"F32", {0}, {}};
  t["b"] = {"BF16", {3, 0}, {}};
  t["c"] = {"I64", {0, 2}, {}};
  t["d"] = {"F16", {0}, {}};
  t["x"] = {"F32", {1}, {5.0f}};
  const auto bytes = serialize_safetensors(t);
  const auto back = parse_safetensors(bytes, "mem");
  const std::string path = tmp_path("empty_tensors.safetensors");
  write_safetensors(path, t);
  const auto from_file = read_safetensors(path);
  std::remove(path.c_str());
  for (const auto* st : {&back, &from_file}) {
    ASSERT_EQ(st->tensors.size(), 5u);
    for (const char* name : {"a", "b", "c", "d"}) {
      EXPECT_EQ(st->at(name).shape, t[name].shape) << name;
      EXPECT_EQ(st->at(name).dtype, t[name].dtype) << name;
      EXPECT_TRUE(st->at(name).data.empty()) << name;
      EXPECT_EQ(st->at(name).numel(), 0) << name;
    }
    EXPECT_EQ(st->at("x").data, (std::vector<float>{5.0f}));
  }
}

// Shapes whose element count overflows int64 are errors naming the tensor, in
// the writer (numel() used to overflow silently: [2^40, 2^40] wrapped to 0
// elements and was accepted with no data) and in the reader.
TEST(Safetensors, ExtremeShapesAreCheckedNotOverflowed) {
  const std::int64_t big = std::int64_t{1} << 40;
  StTensor huge{"F32", {big, big}, {}};
  EXPECT_THROW(huge.numel(), SafetensorsError);
  std::map<std::string, StTensor> t{{"huge", huge}};
  try {
    serialize_safetensors(t);
    FAIL() << "a [2^40, 2^40] tensor with no data was serialised";
  } catch (const SafetensorsError& e) {
    const std::string m = e.what();
    EXPECT_NE(m.find("tensor 'huge'"), std::string::npos) << m;
    EXPECT_NE(m.find("[1099511627776, 1099511627776] has more than 2^63 - 1 elements"), std::string::npos) << m;
    EXPECT_EQ(m.find('\n'), std::string::npos) << m;
  }
  // A zero dimension makes any other dimension harmless: 0 elements.
  EXPECT_EQ((StTensor{"F32", {0, big, big}, {}}.numel()), 0);
  EXPECT_EQ((StTensor{"F32", {big, big, 0}, {}}.numel()), 0);
  EXPECT_EQ((StTensor{"F32", {}, {1.0f}}.numel()), 1);
  EXPECT_THROW((StTensor{"F32", {-1, 2}, {}}.numel()), SafetensorsError);
  // The reader: a header declaring [2^40, 2^40] (or [2^62, 2] of bytes) over 16 bytes of data.
  const auto data = float_bytes({1, 2, 3, 4});
  auto e = error_of(make_file(R"({"w":{"dtype":"F32","shape":[1099511627776,1099511627776],"data_offsets":[0,16]}})", data));
  EXPECT_EQ(e.rfind("bad.safetensors: tensor 'w': shape [1099511627776,1099511627776] overflows", 0), 0u) << e;
  e = error_of(make_file(R"({"w":{"dtype":"U8","shape":[4611686018427387904,2],"data_offsets":[0,16]}})", data));
  EXPECT_EQ(e.rfind("bad.safetensors: tensor 'w': shape [4611686018427387904, 2] x U8 needs", 0), 0u) << e;
  e = error_of(make_file(R"({"w":{"dtype":"F32","shape":[18446744073709551615],"data_offsets":[0,16]}})", data));
  EXPECT_EQ(e.rfind("bad.safetensors: tensor 'w': shape", 0), 0u) << e;
}


// A FIFO or a directory given as a safetensors file is refused before open():
// one line, no hang.
TEST(Safetensors, NonRegularFilesAreRefusedBeforeOpen) {
  namespace fs = std::filesystem;
  const fs::path dir = tmp_path("st_nonregular");
  fs::remove_all(dir);
  fs::create_directories(dir / "model.safetensors");
  const std::string fifo = (dir / "fifo.safetensors").string();
  ASSERT_EQ(::mkfifo(fifo.c_str(), 0600), 0) << fifo;
  for (bool header_only : {false, true}) {
    auto read = [&](const std::string& p) {
      return [p, header_only] {
        if (header_only) read_safetensors_header(p);
        else read_safetensors(p);
      };
    };
    auto e = guard_test::error_without_hanging(fifo, read(fifo));
    EXPECT_EQ(e, fifo + ": expected a regular file, found a FIFO");
    const std::string d = (dir / "model.safetensors").string();
    e = guard_test::error_without_hanging(fifo, read(d));
    EXPECT_EQ(e, d + ": expected a regular file, found a directory");
  }
  fs::remove_all(dir);
}
