#include "guard/io/safetensors.h"
#include "guard/io/file_kind.h"

#include <nlohmann/json.hpp>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <fstream>
#include <functional>
#include <limits>
#include <sstream>

namespace guard::io {

namespace {

using json = nlohmann::json;

// A header beyond this size is refused (the format's own limit is 100 MB).
constexpr std::uint64_t kMaxHeaderBytes = 100ull * 1024 * 1024;

[[noreturn]] void fail(const std::string& what, const std::string& msg) {
  throw SafetensorsError(what + ": " + msg);
}

std::string shape_string(const std::vector<std::int64_t>& shape) {
  std::ostringstream os;
  os << "[";
  for (std::size_t i = 0; i < shape.size(); ++i) os << (i ? ", " : "") << shape[i];
  os << "]";
  return os.str();
}

bool host_is_little_endian() {
  const std::uint16_t one = 1;
  std::uint8_t b;
  std::memcpy(&b, &one, 1);
  return b == 1;
}

std::uint64_t read_u64_le(const std::uint8_t* p) {
  std::uint64_t v = 0;
  for (int i = 7; i >= 0; --i) v = (v << 8) | p[i];
  return v;
}

// Validates the JSON header against a data section of data_size bytes.
std::map<std::string, StEntry> parse_header(const std::string& text, std::uint64_t data_size, const std::string& what,
                                            std::map<std::string, std::string>* metadata_out) {
  json h;
  try {
    h = json::parse(text);
  } catch (const std::exception& e) {
    fail(what, std::string("header is not valid JSON (") + e.what() + ")");
  }
  if (!h.is_object()) fail(what, "header is not a JSON object");
  std::map<std::string, StEntry> entries;
  for (auto it = h.begin(); it != h.end(); ++it) {
    const std::string& name = it.key();
    const json& v = it.value();
    if (name == "__metadata__") {
      if (!v.is_object()) fail(what, "__metadata__ is not an object of strings");
      for (auto m = v.begin(); m != v.end(); ++m) {
        if (!m.value().is_string()) fail(what, "__metadata__." + m.key() + " is not a string");
        if (metadata_out) (*metadata_out)[m.key()] = m.value().get<std::string>();
      }
      continue;
    }
    const std::string where = "tensor '" + name + "'";
    if (!v.is_object()) fail(what, where + ": entry is not an object");
    if (!v.contains("dtype") || !v["dtype"].is_string()) fail(what, where + ": missing string field 'dtype'");
    if (!v.contains("shape") || !v["shape"].is_array()) fail(what, where + ": missing array field 'shape'");
    if (!v.contains("data_offsets") || !v["data_offsets"].is_array() || v["data_offsets"].size() != 2)
      fail(what, where + ": missing field 'data_offsets' = [begin, end]");
    StEntry e;
    e.dtype = v["dtype"].get<std::string>();
    const std::size_t esize = st_dtype_size(e.dtype);
    if (esize == 0)
      fail(what, where + ": unknown dtype '" + e.dtype + "', expected F32, F16, BF16, F64, I64, I32, I16, I8, U8 or BOOL");
    std::uint64_t numel = 1;
    for (const auto& d : v["shape"]) {
      if (!d.is_number_integer() || d.get<std::int64_t>() < 0)
        fail(what, where + ": shape " + v["shape"].dump() + " holds a non-integer or negative dimension");
      const auto n = d.get<std::uint64_t>();
      if (n != 0 && numel > std::numeric_limits<std::uint64_t>::max() / n)
        fail(what, where + ": shape " + v["shape"].dump() + " overflows");
      numel *= n;
      e.shape.push_back(static_cast<std::int64_t>(n));
    }
    for (const auto& o : v["data_offsets"])
      if (!o.is_number_integer() || o.get<std::int64_t>() < 0)
        fail(what, where + ": data_offsets " + v["data_offsets"].dump() + " are not non-negative integers");
    e.begin = v["data_offsets"][0].get<std::uint64_t>();
    e.end = v["data_offsets"][1].get<std::uint64_t>();
    if (e.end < e.begin) fail(what, where + ": data_offsets " + v["data_offsets"].dump() + " end before they begin");
    if (e.end > data_size) {
      std::ostringstream os;
      os << where << ": data_offsets end at " << e.end << " but the data section has only " << data_size
         << " bytes (truncated file?)";
      fail(what, os.str());
    }
    if (numel > std::numeric_limits<std::uint64_t>::max() / esize || e.end - e.begin != numel * esize) {
      std::ostringstream os;
      os << where << ": shape " << shape_string(e.shape) << " x " << e.dtype << " needs " << numel * esize
         << " bytes but data_offsets span " << (e.end - e.begin);
      fail(what, os.str());
    }
    entries.emplace(name, std::move(e));
  }
  // No two tensors may share bytes (empty tensors occupy none).
  std::vector<std::pair<const std::string*, const StEntry*>> order;
  for (const auto& kv : entries)
    if (kv.second.end > kv.second.begin) order.emplace_back(&kv.first, &kv.second);
  std::sort(order.begin(), order.end(),
            [](const auto& a, const auto& b) { return a.second->begin < b.second->begin; });
  for (std::size_t i = 1; i < order.size(); ++i) {
    const StEntry& prev = *order[i - 1].second;
    const StEntry& cur = *order[i].second;
    if (cur.begin < prev.end) {
      std::ostringstream os;
      os << "tensors '" << *order[i - 1].first << "' [" << prev.begin << ", " << prev.end << ") and '"
         << *order[i].first << "' [" << cur.begin << ", " << cur.end << ") overlap";
      fail(what, os.str());
    }
  }
  return entries;
}

// product(shape), checked: every dimension >= 0 and the product within int64
// (a zero dimension makes the product 0 whatever the others are). Empty string
// when it is fine, else what is wrong.
std::string numel_problem(const std::vector<std::int64_t>& shape, std::int64_t* out) {
  std::int64_t n = 1;
  for (auto d : shape)
    if (d < 0) return "shape " + shape_string(shape) + " has a negative dimension";
  for (auto d : shape)
    if (d == 0) {
      *out = 0;
      return "";
    }
  for (auto d : shape) {
    if (n > std::numeric_limits<std::int64_t>::max() / d)
      return "shape " + shape_string(shape) + " has more than 2^63 - 1 elements";
    n *= d;
  }
  *out = n;
  return "";
}

// Converts `n` stored elements at `src` to float32 (nothing for n = 0: an empty
// tensor's buffers may be null, which memcpy must not see).
void convert_to_float(const std::string& dtype, const std::uint8_t* src, std::size_t n, float* dst) {
  if (n == 0) return;
  auto load = [&](auto tag) {
    using T = decltype(tag);
    for (std::size_t i = 0; i < n; ++i) {
      T v;
      std::memcpy(&v, src + i * sizeof(T), sizeof(T));
      dst[i] = static_cast<float>(v);
    }
  };
  if (dtype == "F32") {
    std::memcpy(dst, src, n * 4);
  } else if (dtype == "BF16" || dtype == "F16") {
    const bool bf = dtype == "BF16";
    for (std::size_t i = 0; i < n; ++i) {
      std::uint16_t b;
      std::memcpy(&b, src + i * 2, 2);
      dst[i] = bf ? bf16_to_float(b) : f16_to_float(b);
    }
  } else if (dtype == "F64") {
    load(double{});
  } else if (dtype == "I64") {
    load(std::int64_t{});
  } else if (dtype == "I32") {
    load(std::int32_t{});
  } else if (dtype == "I16") {
    load(std::int16_t{});
  } else if (dtype == "I8") {
    load(std::int8_t{});
  } else if (dtype == "U8" || dtype == "BOOL") {
    load(std::uint8_t{});
  }
}

// Reads the file's 8-byte length and header text; returns the data section offset.
using ReadFn = std::function<void(std::uint64_t offset, std::uint64_t n, std::uint8_t* dst)>;

Safetensors parse_with(std::uint64_t file_size, const ReadFn& read, const std::string& what, bool read_data,
                       std::map<std::string, StEntry>* entries_out) {
  if (!host_is_little_endian()) fail(what, "this reader supports little-endian hosts only");
  if (file_size < 8) {
    std::ostringstream os;
    os << "file has " << file_size << " bytes, expected at least 8 (the header length)";
    fail(what, os.str());
  }
  std::uint8_t len_bytes[8];
  read(0, 8, len_bytes);
  const std::uint64_t n = read_u64_le(len_bytes);
  if (n > kMaxHeaderBytes || n > file_size - 8) {
    std::ostringstream os;
    os << "header length " << n << " exceeds the file (" << file_size << " bytes) or the 100 MB limit";
    fail(what, os.str());
  }
  std::string text(static_cast<std::size_t>(n), '\0');
  read(8, n, reinterpret_cast<std::uint8_t*>(text.data()));
  Safetensors out;
  auto entries = parse_header(text, file_size - 8 - n, what, &out.metadata);
  if (read_data) {
    const std::uint64_t base = 8 + n;
    std::vector<std::uint8_t> buf;
    for (const auto& kv : entries) {
      const StEntry& e = kv.second;
      StTensor t;
      t.dtype = e.dtype;
      t.shape = e.shape;
      const std::size_t numel = static_cast<std::size_t>(t.numel());
      t.data.resize(numel);
      buf.resize(static_cast<std::size_t>(e.end - e.begin));
      if (!buf.empty()) read(base + e.begin, e.end - e.begin, buf.data());
      convert_to_float(e.dtype, buf.data(), numel, t.data.data());
      out.tensors.emplace(kv.first, std::move(t));
    }
  }
  if (entries_out) *entries_out = std::move(entries);
  return out;
}

std::uint64_t file_size_of(std::ifstream& f, const std::string& path) {
  f.seekg(0, std::ios::end);
  const auto end = f.tellg();
  if (end < 0) fail(path, "cannot determine the file size");
  f.seekg(0, std::ios::beg);
  return static_cast<std::uint64_t>(end);
}

// A FIFO, a device or a directory is refused before open() (io/file_kind.h).
void require_regular_file(const std::string& path) {
  if (const char* kind = non_regular_file_kind(path)) fail(path, std::string("expected a regular file, found ") + kind);
}

Safetensors read_file(const std::string& path, bool read_data, std::map<std::string, StEntry>* entries) {
  require_regular_file(path);
  std::ifstream f(path, std::ios::binary);
  if (!f) fail(path, "cannot open the file for reading");
  const std::uint64_t size = file_size_of(f, path);
  ReadFn read = [&](std::uint64_t off, std::uint64_t n, std::uint8_t* dst) {
    f.seekg(static_cast<std::streamoff>(off));
    f.read(reinterpret_cast<char*>(dst), static_cast<std::streamsize>(n));
    if (!f) fail(path, "read error at byte " + std::to_string(off));
  };
  return parse_with(size, read, path, read_data, entries);
}

void append_le(std::vector<std::uint8_t>& out, const void* p, std::size_t n) {
  const auto* b = static_cast<const std::uint8_t*>(p);
  out.insert(out.end(), b, b + n);
}

}  // namespace

std::int64_t StTensor::numel() const {
  std::int64_t n = 0;
  const std::string p = numel_problem(shape, &n);
  if (!p.empty()) throw SafetensorsError("safetensors: tensor " + p);
  return n;
}

const StTensor& Safetensors::at(const std::string& name) const {
  auto it = tensors.find(name);
  if (it == tensors.end()) throw SafetensorsError("safetensors: no tensor named '" + name + "'");
  return it->second;
}

std::size_t st_dtype_size(const std::string& d) {
  if (d == "F32" || d == "I32") return 4;
  if (d == "F16" || d == "BF16" || d == "I16") return 2;
  if (d == "F64" || d == "I64") return 8;
  if (d == "I8" || d == "U8" || d == "BOOL") return 1;
  return 0;
}

std::map<std::string, StEntry> read_safetensors_header(const std::string& path,
                                                       std::map<std::string, std::string>* metadata_out) {
  std::map<std::string, StEntry> entries;
  auto st = read_file(path, false, &entries);
  if (metadata_out) *metadata_out = st.metadata;
  return entries;
}

Safetensors read_safetensors(const std::string& path) { return read_file(path, true, nullptr); }

Safetensors parse_safetensors(const std::vector<std::uint8_t>& bytes, const std::string& what) {
  ReadFn read = [&](std::uint64_t off, std::uint64_t n, std::uint8_t* dst) { std::memcpy(dst, bytes.data() + off, n); };
  return parse_with(bytes.size(), read, what, true, nullptr);
}

std::vector<std::uint8_t> serialize_safetensors(const std::map<std::string, StTensor>& tensors,
                                                const std::map<std::string, std::string>& metadata) {
  if (!host_is_little_endian()) throw SafetensorsError("safetensors: this writer supports little-endian hosts only");
  json header = json::object();
  if (!metadata.empty()) {
    json m = json::object();
    for (const auto& kv : metadata) m[kv.first] = kv.second;
    header["__metadata__"] = m;
  }
  std::vector<std::uint8_t> data;
  for (const auto& kv : tensors) {
    const StTensor& t = kv.second;
    if (kv.first == "__metadata__") throw SafetensorsError("safetensors: '__metadata__' cannot name a tensor");
    std::int64_t numel = 0;
    const std::string bad_shape = numel_problem(t.shape, &numel);
    if (!bad_shape.empty()) throw SafetensorsError("safetensors: tensor '" + kv.first + "': " + bad_shape);
    if (t.data.size() != static_cast<std::uint64_t>(numel)) {
      std::ostringstream os;
      os << "safetensors: tensor '" << kv.first << "' has shape " << shape_string(t.shape) << " (" << numel
         << " elements) but " << t.data.size() << " values";
      throw SafetensorsError(os.str());
    }
    const std::uint64_t begin = data.size();
    if (t.dtype == "F32") {
      if (!t.data.empty()) append_le(data, t.data.data(), t.data.size() * 4);
    } else if (t.dtype == "BF16" || t.dtype == "F16") {
      for (float x : t.data) {
        const std::uint16_t b = t.dtype == "BF16" ? float_to_bf16(x) : float_to_f16(x);
        append_le(data, &b, 2);
      }
    } else if (t.dtype == "I64") {
      for (float x : t.data) {
        const auto v = static_cast<std::int64_t>(std::llround(x));
        append_le(data, &v, 8);
      }
    } else {
      throw SafetensorsError("safetensors: tensor '" + kv.first + "' has dtype '" + t.dtype +
                             "', the writer stores F32, F16, BF16 or I64");
    }
    header[kv.first] = {{"dtype", t.dtype}, {"shape", t.shape}, {"data_offsets", {begin, data.size()}}};
  }
  std::string text = header.dump();
  while (text.size() % 8 != 0) text.push_back(' ');  // keep the data section 8-byte aligned
  std::vector<std::uint8_t> out;
  out.reserve(8 + text.size() + data.size());
  const std::uint64_t n = text.size();
  for (int i = 0; i < 8; ++i) out.push_back(static_cast<std::uint8_t>((n >> (8 * i)) & 0xff));
  out.insert(out.end(), text.begin(), text.end());
  out.insert(out.end(), data.begin(), data.end());
  return out;
}

void write_safetensors(const std::string& path, const std::map<std::string, StTensor>& tensors,
                       const std::map<std::string, std::string>& metadata) {
  const auto bytes = serialize_safetensors(tensors, metadata);
  const std::string tmp = path + ".tmp";
  {
    std::ofstream f(tmp, std::ios::binary | std::ios::trunc);
    if (!f) fail(path, "cannot open '" + tmp + "' for writing");
    f.write(reinterpret_cast<const char*>(bytes.data()), static_cast<std::streamsize>(bytes.size()));
    f.flush();
    if (!f) fail(path, "write error (disk full?)");
  }
  if (std::rename(tmp.c_str(), path.c_str()) != 0) fail(path, "cannot rename '" + tmp + "' into place");
}

std::uint16_t float_to_bf16(float x) {
  std::uint32_t u;
  std::memcpy(&u, &x, 4);
  if ((u & 0x7f800000u) == 0x7f800000u && (u & 0x007fffffu) != 0) return static_cast<std::uint16_t>((u >> 16) | 0x40);  // quiet NaN
  const std::uint32_t rounding = 0x7fffu + ((u >> 16) & 1u);
  return static_cast<std::uint16_t>((u + rounding) >> 16);
}

float bf16_to_float(std::uint16_t bits) {
  const std::uint32_t u = static_cast<std::uint32_t>(bits) << 16;
  float x;
  std::memcpy(&x, &u, 4);
  return x;
}

std::uint16_t float_to_f16(float x) {
  std::uint32_t u;
  std::memcpy(&u, &x, 4);
  const std::uint32_t sign = (u >> 16) & 0x8000u;
  const std::uint32_t abs = u & 0x7fffffffu;
  if (abs >= 0x7f800000u) return static_cast<std::uint16_t>(sign | 0x7c00u | (abs > 0x7f800000u ? 0x200u : 0u));
  if (abs >= 0x477ff000u) return static_cast<std::uint16_t>(sign | 0x7c00u);  // rounds to >= 65520: inf
  if (abs < 0x38800000u) {
    // Subnormal half (or zero): value = m * 2^-24, rounded to nearest even.
    if (abs < 0x33000000u) return static_cast<std::uint16_t>(sign);  // below half the smallest subnormal
    const std::uint32_t e = abs >> 23;
    const std::uint32_t m = (abs & 0x7fffffu) | 0x800000u;
    const std::uint32_t shift = 126 - e;  // 113 - e + 13
    std::uint32_t h = m >> shift;
    const std::uint32_t rem = m & ((1u << shift) - 1);
    const std::uint32_t half = 1u << (shift - 1);
    if (rem > half || (rem == half && (h & 1u))) ++h;
    return static_cast<std::uint16_t>(sign | h);
  }
  std::uint32_t h = ((abs >> 13) - (112u << 10));  // rebias exponent 127 -> 15
  const std::uint32_t rem = abs & 0x1fffu;
  if (rem > 0x1000u || (rem == 0x1000u && (h & 1u))) ++h;
  return static_cast<std::uint16_t>(sign | h);
}

float f16_to_float(std::uint16_t bits) {
  const std::uint32_t sign = static_cast<std::uint32_t>(bits & 0x8000u) << 16;
  const std::uint32_t exp = (bits >> 10) & 0x1fu;
  const std::uint32_t man = bits & 0x3ffu;
  std::uint32_t u;
  if (exp == 0) {
    if (man == 0) {
      u = sign;
    } else {
      const float v = std::ldexp(static_cast<float>(man), -24);
      std::memcpy(&u, &v, 4);
      u |= sign;
    }
  } else if (exp == 31) {
    u = sign | 0x7f800000u | (man << 13);
  } else {
    u = sign | ((exp + 112u) << 23) | (man << 13);
  }
  float x;
  std::memcpy(&x, &u, 4);
  return x;
}

}  // namespace guard::io
