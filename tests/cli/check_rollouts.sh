#!/usr/bin/env bash
# guard check-rollouts: a good rollout file passes with its summary (exit 0); each defect is one
# line on stderr naming the file, the path, what was expected and what was found (exit != 0).
# Usage: check_rollouts.sh path/to/guard [python3 with h5py]
set -u
guard="$1"
py="${2:-/usr/bin/python3}"
fails=0
fail() { echo "FAIL: $*"; fails=$((fails + 1)); }
expect_error() {  # expect_error "text" args...
  local want="$1"; shift
  local err rc
  err=$("$guard" "$@" 2>&1 >/dev/null); rc=$?
  if [ "$rc" -eq 0 ]; then fail "guard $* exited 0"; return; fi
  if ! grep -qF -- "$want" <<<"$err"; then fail "guard $*: expected '$want' in: $err"; return; fi
  if [ "$(printf '%s\n' "$err" | grep -c .)" -ne 1 ]; then fail "guard $*: expected one line, got: $err"; return; fi
  echo "ok: guard $* -> $err"
}
dir="$(mktemp -d /tmp/guard_check_rollouts_XXXXXX)"
trap 'rm -rf "$dir"' EXIT
good="$dir/good.h5"
"$guard" rollout --random-policy tiny --episodes 1 --tasks press_button --out "$good" >/dev/null 2>&1 ||
  { echo "FAIL: could not record a rollout"; exit 1; }

# a good file: the summary, exit 0
out=$("$guard" check-rollouts "$good"); rc=$?
[ "$rc" -eq 0 ] || fail "check-rollouts on a good file exited $rc"
for want in "$good: a guard rollout file, schema version 2" "episodes: 1 (" "press_button: 1 episodes" \
            "variants: kv_top_10," "methods it can feed: safe_mlp, safe_lstm," "stac_single, guard, chance, length"; do
  grep -qF -- "$want" <<<"$out" || fail "summary lacks '$want': $out"
done
"$guard" check-rollouts "$good" --methods guard,stac,fiper >/dev/null || fail "--methods guard,stac,fiper on a good file"
echo "ok: guard check-rollouts $good"

# defects, one copy each (h5py edits)
defect() {  # defect NAME PYTHON-STATEMENTS (f: the open file, e: /data/ep_00000)
  cp "$good" "$dir/$1.h5"
  "$py" -c "import h5py, numpy as np
f = h5py.File('$dir/$1.h5', 'r+'); e = f['data/ep_00000']
$2
f.close()" || fail "could not write defect $1"
  echo "$dir/$1.h5"
}
f=$(defect missing "del e['guard/kv_top_10/features']")
expect_error "$f: /data/ep_00000/guard/kv_top_10/features: expected a float64 dataset of shape (T, 7) with T = " check-rollouts "$f"
f=$(defect dtype "x = e['baselines/tcp'][()]; del e['baselines/tcp']; e['baselines/tcp'] = x.astype(np.float64)")
expect_error "$f: /data/ep_00000/baselines/tcp: expected a float32 dataset of shape (T, 3)" check-rollouts "$f"
expect_error "found dtype float64" check-rollouts "$f"
f=$(defect shape "x = e['timing_ms'][()]; del e['timing_ms']; e['timing_ms'] = x[:, :4]")
expect_error "$f: /data/ep_00000/timing_ms: expected a float64 dataset of shape (T, 5)" check-rollouts "$f"
f=$(defect attr "del e.attrs['success']")
expect_error "$f: /data/ep_00000/@success: expected an integer attribute (1 = success, 0 = failure), found none (missing)" check-rollouts "$f"
f=$(defect task_id "e.attrs['task_id'] = 'press_button'")
expect_error "$f: /data/ep_00000/@task_id: expected an integer task index (task ids are of one type: integers; the name goes in task_name), found the string \"press_button\"" check-rollouts "$f"
f=$(defect version "f.attrs['version'] = 7")
expect_error "$f: /@version: expected a schema version this guard reads (1 or 2), found 7" check-rollouts "$f"
# a file without the baselines' inputs feeds GUARD, not the baselines
f=$(defect noprefix "del e['baselines/prefix_embedding']")
out=$("$guard" check-rollouts "$f") || fail "check-rollouts without baselines exited non-zero"
grep -qF "methods it can feed: guard, chance, length" <<<"$out" || fail "no-baselines summary: $out"
grep -qF "cannot feed safe_mlp, safe_lstm, knn_euclidean, knn_cosine, mahalanobis, pca_kmeans, logpzo, fiper, stac, stac_single: no baselines' inputs (/data/ep_00000/baselines/prefix_embedding is missing)" <<<"$out" || fail "no-baselines reason: $out"
expect_error "$f: /data/ep_00000/baselines/prefix_embedding: expected a float32 dataset of shape (T, E)" check-rollouts "$f" --methods guard,knn_cosine
# flags and files
expect_error "--methods: unknown method \"saf\" (expected safe_mlp |" check-rollouts "$good" --methods guard,saf
expect_error "$dir/none.h5" check-rollouts "$dir/none.h5"
echo "not hdf5" > "$dir/text.h5"
expect_error "$dir/text.h5" check-rollouts "$dir/text.h5"
[ "$fails" -eq 0 ] || { echo "$fails failure(s)"; exit 1; }
