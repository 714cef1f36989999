// The journaled POSIX file driver behind every Hdf5File (internal to guard_io).
//
// HDF5 1.10 rewrites metadata in place (superblock, symbol tables, heaps, B-tree
// nodes) when a session adds or removes objects, in an order that leaves the file
// unreadable if the process dies half-way: killed at one of the 18 pwrites of an
// episode append, records written in earlier sessions stopped opening. This
// driver keeps a rollback journal next to the file ("<file>.journal"): before a
// session overwrites bytes that existed when the file was opened, it appends the
// old bytes to the journal and syncs it; writes past the old end need no copy.
// When the session closes, the file is synced and the journal deleted: that is
// the commit. A journal found on the next open ("hot": no live process holds the
// file) is played back in reverse and the file truncated to its old size, which
// restores the last committed state exactly. The file format is plain HDF5
// (no driver block): h5py and every other reader open it with their own driver.
#pragma once

#include <hdf5.h>

#include <string>

namespace guard::io::detail {

// A new file access property list using the journaled driver (the caller closes it).
hid_t journaled_fapl();

// Path of a file's rollback journal.
std::string journal_path(const std::string& filename);

// Plays back a hot journal of filename, if there is one; returns true when it
// rolled a session back. Does nothing while another process holds the file.
// Throws Hdf5Error naming the file when the journal cannot be applied.
bool recover_journal(const std::string& filename);

}  // namespace guard::io::detail
