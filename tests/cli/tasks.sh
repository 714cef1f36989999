#!/usr/bin/env bash
# guard tasks: the suites' task lists as JSON (counts, registry indices, splits) and the table;
# an unknown suite is a one-line error. Usage: tasks.sh path/to/guard /usr/bin/python3
set -eu
guard="$1"
py="$2"
"$guard" tasks --suite all --json | "$py" -c '
import json, sys
t = json.load(sys.stdin)
assert len(t) == 60, len(t)
assert [x["index"] for x in t] == list(range(60)), "indices follow the registry"
assert [x["suite"] for x in t[:10]] == ["tabletop"] * 10
goal = t[10:]
assert all(x["suite"] == "tabletop-goal" for x in goal)
splits = {}
for x in goal: splits[x["split"]] = splits.get(x["split"], 0) + 1
assert splits == {"train": 34, "held_out_composition": 9, "held_out_wording": 7}, splits
assert len({x["skill"] for x in goal}) == 7, sorted({x["skill"] for x in goal})
assert all(x["instructions"] and x["success_rule"] for x in t)
print("ok: 60 tasks,", splits)
'
n=$("$guard" tasks --suite tabletop | tail -n +2 | wc -l)
[ "$n" -eq 10 ] || { echo "FAIL: tabletop table has $n rows"; exit 1; }
"$guard" tasks --suite tabletop-goal | grep -q "goal_put_red_bowl .*held_out\|goal_put_red_bowl .*train" || { echo "FAIL: no goal_put_red_bowl row"; exit 1; }
err=$("$guard" tasks --suite nope 2>&1 >/dev/null) && { echo "FAIL: unknown suite exited 0"; exit 1; }
[ "$(printf '%s\n' "$err" | grep -c .)" -eq 1 ] || { echo "FAIL: expected one line, got: $err"; exit 1; }
grep -q "tabletop-goal" <<<"$err" || { echo "FAIL: the error does not name the suites: $err"; exit 1; }
echo "ok: $err"
