#include <hdf5.h>

#include <set>
#include <stdexcept>

#include "guard/io/record_store.h"
#include "guard/rollout/runner.h"

namespace guard::rollout {

int merge_rollouts(const std::vector<std::string>& shards, const std::string& out_path) {
  if (shards.empty()) throw std::invalid_argument("merge: no shard files given");
  auto out = io::Hdf5File::open(out_path, io::FileMode::kCreate);
  auto out_data = out.create_group("data");
  std::set<std::int64_t> seen;
  const char* header_keys[] = {"format", "suite", "tasks", "variation", "variants"};
  const char* header_ints[] = {"seed", "episodes_per_task", "n_tasks", "n_samples", "calib_start", "calib_end", "version"};
  int copied = 0;
  for (std::size_t s = 0; s < shards.size(); ++s) {
    auto in = io::Hdf5File::open(shards[s], io::FileMode::kReadOnly);
    if (s == 0) {
      for (auto k : header_keys) out.set_attr(k, in.attr_string(k));
      for (auto k : header_ints) out.set_attr(k, in.attr_int64(k));
    } else {
      for (auto k : header_keys)
        if (in.attr_string(k) != out.attr_string(k))
          throw io::Hdf5Error(shards[s] + ": /" + k + " differs from " + shards[0] + " (not a shard of the same collection)");
      for (auto k : header_ints)
        if (in.attr_int64(k) != out.attr_int64(k))
          throw io::Hdf5Error(shards[s] + ": /" + k + " differs from " + shards[0] + " (not a shard of the same collection)");
    }
    const std::string fp = in.has_attr("fingerprint") ? in.attr_string("fingerprint") : std::string();
    if (s == 0) {
      if (!fp.empty()) out.set_attr("fingerprint", fp);
      out.set_attr("shard_index", 0);
      out.set_attr("shard_count", 1);
    } else {
      const std::string first = out.has_attr("fingerprint") ? out.attr_string("fingerprint") : std::string();
      const auto diffs = fingerprint_differences(first.empty() ? "{}" : first, fp.empty() ? "{}" : fp);
      if (!diffs.empty())
        throw io::Hdf5Error(shards[s] + ": /fingerprint differs from " + shards[0] + ": " + diffs.front() +
                            " (not a shard of the same run)");
    }
    auto data = in.open_group("data");
    for (const auto& name : io::list_records(data, "ep_")) {  // complete episodes only
      auto g = data.open_group(name);
      const auto gi = g.attr_int64("global_index");
      if (!seen.insert(gi).second)
        throw io::Hdf5Error(shards[s] + ": /data/" + name + ": episode " + std::to_string(gi) + " is in two shards");
      const std::string path = "data/" + name;
      if (H5Ocopy(static_cast<hid_t>(in.id()), path.c_str(), static_cast<hid_t>(out.id()), path.c_str(), H5P_DEFAULT,
                  H5P_DEFAULT) < 0)
        throw io::Hdf5Error(out_path + ": /" + path + ": copy from " + shards[s] + " failed");
      ++copied;
    }
  }
  out.close();
  return copied;
}

}  // namespace guard::rollout
