"""Two rollout files hold the same run bit for bit: the same file attributes, the same
episode groups, and in each the same attributes and dataset bytes (dtype, shape, values),
wall-clock timings (timing_ms) aside. Written from the HDF5 files alone (h5py), not from
the C++ reader. Exit 0 when equal, 1 naming the first difference."""
import sys

import h5py
import numpy as np

SKIP = {"timing_ms"}  # wall-clock milliseconds differ between any two runs


def attrs(obj):
    out = {}
    for k, v in obj.attrs.items():
        out[k] = v.tolist() if isinstance(v, np.ndarray) else v
    return out


def walk(group, prefix=""):
    """path -> (kind, payload) for every object below group, in name order."""
    items = {}
    for name in sorted(group.keys()):
        obj = group[name]
        path = prefix + "/" + name
        if name in SKIP:
            continue
        if isinstance(obj, h5py.Group):
            items[path] = ("group", attrs(obj))
            items.update(walk(obj, path))
        else:
            data = obj[()]
            items[path] = ("dataset", (str(obj.dtype), obj.shape, np.asarray(data).tobytes(), attrs(obj)))
    return items


def main(a_path, b_path):
    with h5py.File(a_path, "r") as a, h5py.File(b_path, "r") as b:
        fa, fb = attrs(a), attrs(b)
        for k in sorted(set(fa) | set(fb)):
            if fa.get(k) != fb.get(k):
                print(f"file attribute {k}: {fa.get(k)!r} != {fb.get(k)!r}")
                return 1
        wa, wb = walk(a), walk(b)
        if list(wa) != list(wb):
            only = sorted(set(wa) ^ set(wb))
            print(f"objects differ: {only[:5]} ({len(only)} in all)")
            return 1
        for path in wa:
            if wa[path] != wb[path]:
                print(f"{path} differs")
                return 1
        episodes = len(a["data"].keys())
        print(f"same run: {episodes} episodes, {len(wa)} objects")
        return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1], sys.argv[2]))
