// Crash-consistent records in an HDF5 group: the episodes of a rollout file and
// the demonstrations of a demo file. A record becomes visible under its name only
// when it is complete, so a process killed at any point (SIGKILL, power loss of
// the writer, a full disk) loses at most the record in flight.
//
// How a record is written (append_record):
//   1. its group is written under a temporary name "~partial.<name>.<k>" (k: the
//      first number not in use), then marked complete (attribute "complete" = 1);
//   2. the link is renamed to <name> (one metadata change, H5Lmove);
//   3. the caller closes the file, which flushes the metadata to disk.
// What a later writer does first (sweep_incomplete, in its own open/close before
// any append): every temporary name, every group without the marker and every
// link whose object no longer opens is deleted; a link HDF5 cannot delete (its
// object header was torn) is renamed out of the way. Readers see only complete
// records: list_records() returns names with the record prefix that open as
// complete groups.
//
// Tested by killing a child process at every pwrite of an append (fault
// injection below HDF5, tests/io/test_record_store.cpp) and resuming.
#pragma once

#include <functional>
#include <string>
#include <vector>

#include "guard/io/hdf5.h"

namespace guard::io {

// Prefix of the temporary name a record is written under.
inline constexpr const char* kPartialPrefix = "~partial.";

// What sweep_incomplete removed (names, for the caller's log).
struct SweepReport {
  std::vector<std::string> removed;   // partial names, incomplete groups, dangling links
  std::vector<std::string> stranded;  // links HDF5 could not delete, renamed to "~stranded.<k>"
  bool empty() const { return removed.empty() && stranded.empty(); }
};

// Removes what a killed writer left under parent (see the header comment).
SweepReport sweep_incomplete(Hdf5Group& parent);

// Writes one record: fill(group) writes the group's content under a temporary
// name, then it is marked complete and renamed to name. Throws Hdf5Error when
// name already exists (nothing is written then) or when a write fails (the
// partial group is deleted when HDF5 still can).
void append_record(Hdf5Group& parent, const std::string& name, const std::function<void(Hdf5Group&)>& fill);

// Names of the complete records under parent that start with prefix, sorted.
std::vector<std::string> list_records(const Hdf5Group& parent, const std::string& prefix);

}  // namespace guard::io
