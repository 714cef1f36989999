#!/usr/bin/env bash
# Each bad value must fail (non-zero exit) with one line on stderr that contains the expected
# text, before any episode runs (issue 29, finding 5). Usage: bad_flags.sh path/to/guard
set -u
guard="$1"
fails=0
expect_error() {  # expect_error "text" args...
  local want="$1"; shift
  local err rc
  err=$("$guard" "$@" 2>&1 >/dev/null); rc=$?
  if [ "$rc" -eq 0 ]; then echo "FAIL: guard $* exited 0"; fails=$((fails + 1)); return; fi
  if ! grep -qF -- "$want" <<<"$err"; then
    echo "FAIL: guard $*: expected '$want' in: $err"; fails=$((fails + 1)); return
  fi
  if [ "$(printf '%s\n' "$err" | grep -c .)" -ne 1 ]; then
    echo "FAIL: guard $*: expected one line, got: $err"; fails=$((fails + 1)); return
  fi
  echo "ok: guard $* -> $err"
}
out="$(mktemp -u /tmp/guard_cli_XXXXXX).h5"
common=(--random-policy tiny --episodes 1 --out "$out")
expect_error "--shard 'a/b': expected i/n with integers 0 <= i < n" rollout "${common[@]}" --shard a/b
expect_error "--shard '3/3': expected i/n" rollout "${common[@]}" --shard 3/3
expect_error "--shard '1': expected i/n" eval-policy --random-policy tiny --episodes 1 --shard 1
expect_error "--seed: expected a number >= 0, got '-1'" rollout "${common[@]}" --seed -1
expect_error "--n-action-steps: expected a number >= 0" rollout "${common[@]}" --n-action-steps -1
expect_error "an empty task id" rollout "${common[@]}" --tasks press_button,
expect_error "an empty task id" eval-policy --random-policy tiny --episodes 1 --tasks press_button,,open_drawer
expect_error "--threads: expected a number > 0" rollout "${common[@]}" --threads 0
# outputs and inputs checked before any work
file="$(mktemp /tmp/guard_cli_file_XXXXXX)"
expect_error "--out $file: exists and is not a folder" eval-policy --random-policy tiny --episodes 1 --out "$file"
echo "not json" > "$file"
expect_error "--out $file: exists and is not a folder" evaluate --rollouts "$file" --out "$file"
dir="$(mktemp -d /tmp/guard_cli_dir_XXXXXX)"
expect_error "--overhead $file: not valid JSON" evaluate --rollouts "$file" --out "$dir" --overhead "$file"
# fit-detector: a folder that is not a detector, a bad alpha
expect_error "--alpha: expected a number in (0, 1), got '1.5'" fit-detector --rollouts "$file" --out "$dir" --alpha 1.5
expect_error "guard.json: missing" rollout "${common[@]}" --detector "$dir"
expect_error "--stop-on-alarm requires --detector" rollout "${common[@]}" --stop-on-alarm
expect_error "--hold-out: bogus not in {tasks,skills}" evaluate --rollouts "$file" --out "$dir" --hold-out bogus
expect_error "--freeze: text not in {none,vision,vlm}" train-policy --demos "$file" --out "$dir" --freeze text
expect_error "--vlm-colour-swap: Value 1.5 not in range" train-policy --demos "$file" --out "$dir" --vlm-colour-swap 1.5
expect_error "--vlm-xy-weight: expected a number > 0, got '0'" train-policy --demos "$file" --out "$dir" --vlm-xy-weight 0
expect_error "--vlm-offset-weight: expected a number >= 0, got '-1'" train-policy --demos "$file" --out "$dir" --vlm-offset-weight -1
expect_error "--gripper: half not in {continuous,binary}" eval-policy --random-policy tiny --episodes 1 --gripper half
expect_error "--gripper: half not in {continuous,binary}" demo --out "$dir/demo" --gripper half
expect_error "--threads: expected a number >= 0" train-policy --demos "$file" --out "$dir" --threads -1
expect_error "--takeover-min requires --takeover-policy" collect-demos --out "$dir/t.h5" --takeover-min 8
expect_error "--extra-demos applies to --arch smolvla only" train-policy --arch pi0 --demos "$file" --out "$dir" --extra-demos "$file"
expect_error "bench train: --threads must list counts >= 1" bench train --threads 1,0
expect_error "--suite: tabletop_goal not in {tabletop-goal,tabletop}" demo --out "$dir/demo" --suite tabletop_goal
# an unknown command names the closest one
expect_error "unknown command 'rolout' (did you mean 'rollout'?)" rolout --episodes 1
expect_error "unknown command 'overhed' (did you mean 'overhead'?)" bench overhed
# --version: guard's, libtorch's and MuJoCo's versions and the BLAS library
version=$("$guard" --version)
if grep -qE '^guard [0-9]+\.[0-9]+\.[0-9]+ \(libtorch [0-9.]+, MuJoCo [0-9.]+, (EGL|OSMESA), BLAS .+\)$' <<<"$version"; then
  echo "ok: guard --version -> $version"
else
  echo "FAIL: guard --version: $version"; fails=$((fails + 1))
fi
rm -rf "$file" "$dir"
rm -f "$out"
[ "$fails" -eq 0 ] || { echo "$fails failure(s)"; exit 1; }
