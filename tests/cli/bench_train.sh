#!/usr/bin/env bash
# guard bench train: a tiny config's action stage timed with 1, 2 and 3 worker threads; every
# count must take the same steps (same losses, bit for bit) and report a positive time.
# Usage: bench_train.sh path/to/guard path/to/python3
set -eu
guard="$1"; py="$2"
out="$("$guard" bench train --config tiny --batch 8 --tasks-per-batch 4 --steps 2 --warmup 1 --threads 1,2,3 --json)"
"$py" - "$out" <<'PYEOF'
import json, sys
r = json.loads(sys.argv[1])
runs = r["runs"]
assert [x["threads"] for x in runs] == [1, 2, 3], runs
assert all(x["stage"] == "action" for x in runs), runs  # synthetic demos: no grounding rows, no VLM stage
assert all(x["same_losses_as_first"] for x in runs), runs
assert all(x["seconds_per_step"] > 0 for x in runs), runs
assert runs[0]["speedup_vs_first"] == 1.0, runs
print("ok:", [(x["threads"], round(x["seconds_per_step"], 4)) for x in runs])
PYEOF
