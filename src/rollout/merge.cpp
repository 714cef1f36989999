#include <hdf5.h>

#include <filesystem>
#include <map>
#include <set>
#include <stdexcept>
#include <system_error>
#include <unistd.h>

#include "guard/io/record_store.h"
#include "guard/rollout/runner.h"

namespace guard::rollout {

namespace {

// "2, 5, 7" (at most 10 listed)
std::string list_text(const std::vector<std::int64_t>& xs) {
  std::string s;
  for (std::size_t i = 0; i < xs.size() && i < 10; ++i) s += (i ? ", " : "") + std::to_string(xs[i]);
  if (xs.size() > 10) s += ", ... (" + std::to_string(xs.size()) + " in all)";
  return s;
}

}  // namespace

int merge_rollouts(const std::vector<std::string>& shards, const std::string& out_path) {
  namespace fs = std::filesystem;
  if (shards.empty()) throw std::invalid_argument("merge: no shard files given");
  {
    std::vector<std::string> absent;
    for (const auto& s : shards)
      if (!fs::exists(s)) absent.push_back(s);
    if (!absent.empty()) {
      std::string names;
      for (const auto& a : absent) names += (names.empty() ? "" : ", ") + a;
      throw std::invalid_argument("merge: " + std::to_string(absent.size()) + " of " + std::to_string(shards.size()) +
                                  " shard files missing: " + names);
    }
  }
  // Written under a temporary name and renamed at the end: a failed merge leaves no file
  // that looks complete at out_path.
  const std::string tmp = out_path + ".merging-" + std::to_string(::getpid());
  struct RemoveOnError {
    std::string path;
    bool keep = false;
    ~RemoveOnError() {
      if (keep) return;
      std::error_code ec;
      fs::remove(path, ec);
      fs::remove(path + ".journal", ec);
    }
  } guard_tmp{tmp};
  auto out = io::Hdf5File::open(tmp, io::FileMode::kCreate);
  auto out_data = out.create_group("data");
  std::set<std::int64_t> seen;
  const char* header_keys[] = {"format", "suite", "tasks", "variation", "variants"};
  const char* header_ints[] = {"seed", "episodes_per_task", "n_tasks", "n_samples", "calib_start", "calib_end", "version"};
  int copied = 0;
  std::int64_t shard_count = -1;
  std::map<std::int64_t, std::string> shard_file;  // shard index -> file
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
    // Which shard of how many: every file of one merge is a shard of one split of the run.
    if (in.has_attr("shard_count") && in.has_attr("shard_index")) {
      const auto count = in.attr_int64("shard_count"), index = in.attr_int64("shard_index");
      if (shard_count < 0) shard_count = count;
      if (count != shard_count)
        throw io::Hdf5Error(shards[s] + ": /shard_count is " + std::to_string(count) + ", " + shards[0] + "'s is " +
                            std::to_string(shard_count) + " (shards of different splits of the run)");
      shard_file.emplace(index, shards[s]);  // a spill file (<out>.unwritten-<pid>.h5) is its shard's second file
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
  // Every shard of the split, and every episode of the run (a shard cut short by a cancelled
  // or failed job is named, so the merge never passes for the whole collection).
  if (shard_count > 1) {
    std::vector<std::int64_t> missing;
    for (std::int64_t i = 0; i < shard_count; ++i)
      if (!shard_file.count(i)) missing.push_back(i);
    if (!missing.empty())
      throw std::invalid_argument("merge: shards " + list_text(missing) + " of " + std::to_string(shard_count) +
                                  " missing (every shard of the run is needed)");
  }
  const std::int64_t total = out.attr_int64("episodes_per_task") * out.attr_int64("n_tasks");
  std::vector<std::int64_t> absent_episodes;
  for (std::int64_t g = 0; g < total; ++g)
    if (!seen.count(g)) absent_episodes.push_back(g);
  if (!absent_episodes.empty()) {
    const std::int64_t n = std::max<std::int64_t>(1, shard_count);
    std::string where = shard_count > 1 ? " (shard " + std::to_string(absent_episodes.front() % n) + ": " +
                                              shard_file[absent_episodes.front() % n] + ")"
                                        : "";
    throw std::invalid_argument("merge: " + std::to_string(absent_episodes.size()) + " of " + std::to_string(total) +
                                " episodes missing, global indices " + list_text(absent_episodes) + where +
                                "; finish the shard with guard rollout --resume");
  }
  out.close();
  fs::rename(tmp, out_path);
  guard_tmp.keep = true;
  return copied;
}

}  // namespace guard::rollout
