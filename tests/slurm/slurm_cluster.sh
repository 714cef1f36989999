#!/usr/bin/env bash
# guard slurm on a real Slurm cluster: a single-node cluster on localhost
# (scripts/slurm_local.sh: munged, slurmctld, slurmd under a temporary folder).
#   1. a 2-shard rollout array + the merge job: the merged file equals a one-process run
#      bit for bit (timings aside; tests/slurm/compare_rollouts.py reads both with h5py);
#   2. a second array with one task cancelled while it runs: status names it, resubmit runs
#      it again with --resume, and the merged file again equals the one-process run;
#   3. the evaluation's search as an array of units, GUARD's variant refits as a second array,
#      then the report job: results.json equals
#      the one-machine guard evaluate (timings aside), scores.jsonl byte for byte;
#   4. a merge that lacks a shard names it.
# Exit 77 (skipped) without slurm-wlm/munge or root. The daemons it started are stopped by PID.
set -euo pipefail
GUARD=$(realpath "$1")
SRC=$(cd "$(dirname "$0")/../.." && pwd)
PY=/usr/bin/python3

for prog in munged slurmctld slurmd sbatch squeue scancel; do
  command -v "$prog" >/dev/null || { echo "skip: $prog not installed (scripts/setup.sh installs slurm-wlm and munge)"; exit 77; }
done
[ "$(id -u)" -eq 0 ] || { echo "skip: needs root for a local cluster"; exit 77; }

T=$(mktemp -d /tmp/guard_slurm_test.XXXXXX)
export SLURM_LOCAL_PORT=$((17000 + RANDOM % 2000 * 2))
cleanup() {
  bash "$SRC/scripts/slurm_local.sh" stop "$T/cluster" || true
  if [ "${KEEP:-0}" != 1 ]; then rm -rf "$T"; fi
}
trap cleanup EXIT
eval "$(bash "$SRC/scripts/slurm_local.sh" start "$T/cluster")"
echo "cluster up: $SLURM_CONF"

fail() { echo "FAIL: $*"; for f in "$T"/*/logs/*; do [ -f "$f" ] && { echo "== $f"; tail -5 "$f"; }; done; exit 1; }

# Waits until job $1 has left the queue (at most $2 s).
wait_job() {
  for _ in $(seq $(( $2 * 2 ))); do
    [ -z "$(squeue -h -j "$1" -t PD,R,CF,CG,S -o '%i' 2>/dev/null)" ] && return 0
    sleep 0.5
  done
  squeue
  fail "job $1 still queued after $2 s"
}

ROLL=(--random-policy tiny --tasks press_button,close_drawer --episodes 3 --samples 2 --seed 4)

# One process: the reference.
"$GUARD" rollout "${ROLL[@]}" --out "$T/one.h5" 2> "$T/one.log" || { cat "$T/one.log"; fail "one-process rollout"; }

# 1. Two shards as an array, the merge after it.
"$GUARD" slurm rollout --work "$T/r1" --shards 2 --dry-run -- "${ROLL[@]}" --out "$T/r1.h5" > "$T/dry.txt"
grep -q -- '--array=0-1' "$T/dry.txt" || fail "dry run: no --array=0-1 in the array script"
grep -q -- '--shard "$task/2" --resume' "$T/dry.txt" || fail "dry run: the array task does not run --shard i/2 --resume"
[ -z "$(squeue -h)" ] || fail "a dry run submitted jobs"
"$GUARD" slurm rollout --work "$T/r1" --shards 2 --time 10:00 -- "${ROLL[@]}" --out "$T/r1.h5" > "$T/r1.id"
final=$("$PY" -c "import json,sys; print(json.load(open(sys.argv[1]))['final_job'])" "$T/r1/slurm.json")
wait_job "$final" 180
[ -f "$T/r1.h5" ] || fail "the merge job wrote no $T/r1.h5"
"$PY" "$SRC/tests/slurm/compare_rollouts.py" "$T/one.h5" "$T/r1.h5" || fail "merged shards differ from the one-process run"
"$GUARD" slurm status "$T/r1" | tee "$T/status1.txt"
grep -q "rollout array job .*: 2 tasks: 2 done" "$T/status1.txt" || fail "status: expected 2 done tasks"
grep -q "episodes written: 6 of 6" "$T/status1.txt" || fail "status: expected 6 of 6 episodes"
grep -q "merge job .*: done" "$T/status1.txt" || fail "status: expected the merge job done"
"$GUARD" slurm status "$(cat "$T/r1.id")" > /dev/null || fail "status by job id"

# 4. A merge without shard 1 names it.
if "$GUARD" merge "$T/r1/shards/shard-0.h5" --out "$T/lacking.h5" 2> "$T/lacking.txt"; then fail "a merge without shard 1 passed"; fi
grep -q "shards 1 of 2 missing" "$T/lacking.txt" || { cat "$T/lacking.txt"; fail "the merge did not name shard 1"; }
[ ! -e "$T/lacking.h5" ] || fail "a failed merge left its output"

# 2. One task cancelled while it runs, resubmitted: it resumes, nothing lost or repeated.
ROLL2=(--random-policy tiny --tasks press_button,close_drawer --episodes 6 --samples 2 --seed 4)
"$GUARD" rollout "${ROLL2[@]}" --out "$T/two.h5" 2> "$T/two.log" || fail "one-process rollout (2)"
"$GUARD" slurm rollout --work "$T/r2" --shards 2 -- "${ROLL2[@]}" --out "$T/r2.h5" > "$T/r2.id"
array=$(cat "$T/r2.id")
for _ in $(seq 120); do
  # cancel task 1 once it runs and has written at least one episode (its log shows progress)
  if squeue -h -r -j "$array" -o '%i %T' | grep -q "^${array}_1 RUNNING" &&
     grep -qs "1/6 episodes\|2/6 episodes" "$T"/r2/logs/rollout-"${array}"_1.out; then break; fi
  sleep 0.5
done
scancel "${array}_1"
for _ in $(seq 120); do
  [ -z "$(squeue -h -r -j "$array" -t PD,R,CF,CG,S -o '%i')" ] && break
  sleep 0.5
done
"$GUARD" slurm status "$T/r2" | tee "$T/status2.txt"
grep -q "rollout task 1: cancelled" "$T/status2.txt" || fail "status: task 1 should be cancelled"
"$GUARD" slurm resubmit "$T/r2" > "$T/r2.resubmitted"
final=$("$PY" -c "import json,sys; print(json.load(open(sys.argv[1]))['final_job'])" "$T/r2/slurm.json")
wait_job "$final" 180
[ -f "$T/r2.h5" ] || fail "the resubmitted merge wrote no $T/r2.h5"
"$PY" "$SRC/tests/slurm/compare_rollouts.py" "$T/two.h5" "$T/r2.h5" || fail "resumed shards differ from the one-process run"
grep -q "resumed" "$T"/r2/logs/rollout-"$(cat "$T/r2.resubmitted")"_1.out || fail "the resubmitted task did not resume"
"$GUARD" slurm status "$T/r2" | grep -q "episodes written: 12 of 12" || fail "status after resubmit: 12 of 12 episodes"

# 3. The evaluation's search as units: the same results.json as one machine.
syn=$("$GUARD" bench evaluate --keep "$T/syn" --episodes-per-task 6 --file-only)
EV=(--rollouts "$syn" --methods length,chance,safe_mlp,stac,guard --budget 2 --guard-budget 2 --quick --no-figures
    --splits 3 --bootstrap 50 --variant-seeds 1 --eval-threads 1)
"$GUARD" evaluate "${EV[@]}" --out "$T/eval_one" 2> "$T/eval_one.log" || { tail "$T/eval_one.log"; fail "one-machine evaluate"; }
"$GUARD" slurm evaluate --work "$T/e1" --configs-per-unit 1 -- "${EV[@]}" --out "$T/eval_slurm" > "$T/e1.id"
final=$("$PY" -c "import json,sys; print(json.load(open(sys.argv[1]))['final_job'])" "$T/e1/slurm.json")
wait_job "$final" 300
[ -f "$T/eval_slurm/results.json" ] || fail "the report job wrote no results.json"
"$PY" - "$T/eval_one/results.json" "$T/eval_slurm/results.json" <<'EOF' || fail "results.json differs from the one-machine run"
import json, sys
def strip(j):
    if isinstance(j, dict):
        return {k: strip(v) for k, v in j.items() if k != "seconds"}
    if isinstance(j, list):
        return [strip(v) for v in j]
    return j
a, b = (strip(json.load(open(p))) for p in sys.argv[1:3])
if a != b:
    for k in sorted(set(a) | set(b)):
        if a.get(k) != b.get(k):
            print("results.json differs at", k)
    sys.exit(1)
print("results.json: same as the one-machine run (%d methods)" % len(a["methods"]))
EOF
cmp "$T/eval_one/scores.jsonl" "$T/eval_slurm/scores.jsonl" || fail "scores.jsonl differs"
units=$("$PY" -c "import json,sys; print(json.load(open(sys.argv[1]))['stages'][0]['tasks'])" "$T/e1/slurm.json")
variants=$("$PY" -c "import json,sys; print(json.load(open(sys.argv[1]))['stages'][1]['tasks'])" "$T/e1/slurm.json")
"$GUARD" slurm status "$T/e1" | tee "$T/status3.txt"
grep -q "unit array job .*: $units tasks: $units done" "$T/status3.txt" || fail "status: expected $units done units"
grep -q "variant array job .*: $variants tasks: $variants done" "$T/status3.txt" || fail "status: expected $variants done variant units"
echo "PASS: rollout array + merge, cancel + resubmit, search units + variant units + report ($units + $variants units)"
