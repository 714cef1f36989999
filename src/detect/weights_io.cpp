// Minimal F32 safetensors I/O.
#include "weights_io.h"

#include <cstring>
#include <fstream>
#include <nlohmann/json.hpp>
#include <stdexcept>

namespace guard::detail {

void write_safetensors_f32(const std::string& path, const std::map<std::string, F32Tensor>& tensors,
                           const std::map<std::string, std::string>& metadata) {
  nlohmann::json header = nlohmann::json::object();
  if (!metadata.empty()) header["__metadata__"] = metadata;
  uint64_t offset = 0;
  for (const auto& [name, t] : tensors) {
    uint64_t n = 1;
    for (int64_t d : t.shape) n *= static_cast<uint64_t>(d);
    if (n != t.data.size())
      throw std::invalid_argument(path + ": tensor '" + name + "': shape has " + std::to_string(n) + " elements, data " +
                                  std::to_string(t.data.size()));
    header[name] = {{"dtype", "F32"}, {"shape", t.shape}, {"data_offsets", {offset, offset + 4 * n}}};
    offset += 4 * n;
  }
  std::string h = header.dump();
  while (h.size() % 8 != 0) h.push_back(' ');  // align the data block to 8 bytes
  std::ofstream out(path, std::ios::binary | std::ios::trunc);
  if (!out) throw std::runtime_error(path + ": cannot open for writing");
  const uint64_t hl = h.size();
  unsigned char len[8];
  for (int i = 0; i < 8; ++i) len[i] = static_cast<unsigned char>((hl >> (8 * i)) & 0xff);
  out.write(reinterpret_cast<const char*>(len), 8);
  out.write(h.data(), static_cast<std::streamsize>(h.size()));
  for (const auto& [name, t] : tensors)  // x86-64 is little-endian, as the format requires
    out.write(reinterpret_cast<const char*>(t.data.data()), static_cast<std::streamsize>(4 * t.data.size()));
  out.close();
  if (!out) throw std::runtime_error(path + ": write failed");
}

std::map<std::string, F32Tensor> read_safetensors_f32(const std::string& path) {
  std::ifstream in(path, std::ios::binary | std::ios::ate);
  if (!in) throw std::runtime_error(path + ": cannot open safetensors file");
  const auto size = static_cast<uint64_t>(in.tellg());
  in.seekg(0);
  if (size < 8) throw std::runtime_error(path + ": truncated safetensors file (" + std::to_string(size) + " bytes)");
  unsigned char len[8];
  in.read(reinterpret_cast<char*>(len), 8);
  uint64_t hl = 0;
  for (int i = 0; i < 8; ++i) hl |= static_cast<uint64_t>(len[i]) << (8 * i);
  if (hl > size - 8) throw std::runtime_error(path + ": header length " + std::to_string(hl) + " exceeds the file");
  std::string h(hl, '\0');
  in.read(h.data(), static_cast<std::streamsize>(hl));
  nlohmann::json header;
  try {
    header = nlohmann::json::parse(h);
  } catch (const nlohmann::json::exception& e) {
    throw std::runtime_error(path + ": header is not valid JSON (" + e.what() + ")");
  }
  const uint64_t data_size = size - 8 - hl;
  std::vector<char> data(data_size);
  in.read(data.data(), static_cast<std::streamsize>(data_size));
  if (!in) throw std::runtime_error(path + ": could not read the data block");
  std::map<std::string, F32Tensor> out;
  for (auto it = header.begin(); it != header.end(); ++it) {
    if (it.key() == "__metadata__") continue;
    const auto& v = it.value();
    const std::string where = path + ": tensor '" + it.key() + "'";
    if (!v.is_object() || !v.contains("dtype") || !v.contains("shape") || !v.contains("data_offsets"))
      throw std::runtime_error(where + ": expected dtype, shape and data_offsets");
    if (v["dtype"] != "F32") throw std::runtime_error(where + ", field dtype: expected F32, got " + v["dtype"].dump());
    F32Tensor t;
    t.shape = v["shape"].get<std::vector<int64_t>>();
    const auto off = v["data_offsets"].get<std::vector<uint64_t>>();
    uint64_t n = 1;
    for (int64_t d : t.shape) {
      if (d < 0) throw std::runtime_error(where + ", field shape: negative extent");
      n *= static_cast<uint64_t>(d);
    }
    if (off.size() != 2 || off[0] > off[1] || off[1] > data_size || off[1] - off[0] != 4 * n)
      throw std::runtime_error(where + ", field data_offsets: inconsistent with shape or file size (truncated file?)");
    t.data.resize(n);
    std::memcpy(t.data.data(), data.data() + off[0], 4 * n);
    out.emplace(it.key(), std::move(t));
  }
  return out;
}

}  // namespace guard::detail
