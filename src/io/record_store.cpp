// Crash-consistent records (see include/guard/io/record_store.h).
#include "guard/io/record_store.h"

namespace guard::io {
namespace {

bool starts_with(const std::string& s, const char* prefix) { return s.rfind(prefix, 0) == 0; }

// A free name "<stem><k>" under parent, k = 0, 1, ...
std::string free_name(const Hdf5Group& parent, const std::string& stem) {
  for (int k = 0;; ++k) {
    std::string name = stem + std::to_string(k);
    if (!parent.exists(name)) {
      bool link = false;
      for (const auto& l : parent.list_links()) link = link || l == name;
      if (!link) return name;
    }
  }
}

}  // namespace

SweepReport sweep_incomplete(Hdf5Group& parent) {
  SweepReport report;
  for (const std::string& name : parent.list_links()) {
    if (starts_with(name, "~stranded.")) continue;  // already out of the way
    bool keep = false;
    if (!starts_with(name, kPartialPrefix) && parent.has_group(name)) {
      try {
        keep = parent.open_group(name).is_complete();
      } catch (const Hdf5Error&) {
        keep = false;
      }
    }
    if (keep) continue;
    try {
      parent.remove(name);
      report.removed.push_back(name);
    } catch (const Hdf5Error&) {
      // the object's header is torn: H5Ldelete cannot adjust its reference count
      const std::string to = free_name(parent, "~stranded.");
      parent.move(name, to);
      report.stranded.push_back(name);
    }
  }
  return report;
}

void append_record(Hdf5Group& parent, const std::string& name, const std::function<void(Hdf5Group&)>& fill) {
  if (parent.exists(name)) throw Hdf5Error(parent.file_name() + ": " + parent.path() + (parent.path() == "/" ? "" : "/") + name +
                                           ": cannot append the record: the name already exists");
  const std::string tmp = free_name(parent, std::string(kPartialPrefix) + name + ".");
  try {
    Hdf5Group g = parent.create_group(tmp);
    fill(g);
    g.mark_complete();
  } catch (...) {
    try {
      parent.remove(tmp);
    } catch (const Hdf5Error&) {
    }
    throw;
  }
  parent.move(tmp, name);
}

std::vector<std::string> list_records(const Hdf5Group& parent, const std::string& prefix) {
  std::vector<std::string> out;
  for (const std::string& name : parent.list_groups()) {
    if (!starts_with(name, prefix.c_str())) continue;
    try {
      if (parent.open_group(name).is_complete()) out.push_back(name);
    } catch (const Hdf5Error&) {
    }
  }
  return out;
}

}  // namespace guard::io
