#!/usr/bin/env bash
# Bounded libFuzzer run of GUARD's parsers (ASan + UBSan, fatal on any report):
#
#   bash scripts/fuzz.sh [seconds per target, default 60] [target ...]
#
# Configures and builds build-fuzz (cmake -S fuzz: torch-free, never build/),
# then for each target (default: fuzz_safetensors fuzz_tokenizer
# fuzz_rollout_reader fuzz_lerobot_config) first replays fuzz/regressions/<target>/ if present and
# then fuzzes for the given time on a copy of fuzz/corpus/<target>/ in a temporary
# work directory (the repository is never written). Exits non-zero on any finding
# (crash, sanitizer report, leak, timeout, out-of-memory, unexpected exception
# type) and prints the reproducer path; replay it with
#   build-fuzz/<target> <reproducer>
# GUARD_FUZZ_BUILD_DIR overrides build-fuzz; GUARD_FUZZ_KEEP=1 keeps the work dir;
# GUARD_FUZZ_SEED (default 1) fixes libFuzzer's seed, so runs explore the same inputs
# in the same order (how far they get depends on the time bound).
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$(pwd)

SECS=${1:-60}
if [ "$#" -gt 0 ]; then shift; fi
if ! [[ "$SECS" =~ ^[0-9]+$ ]] || [ "$SECS" -lt 1 ]; then
  echo "fuzz: seconds per target must be a positive integer, got '$SECS'" >&2
  exit 2
fi
TARGETS=("$@")
if [ "${#TARGETS[@]}" -eq 0 ]; then TARGETS=(fuzz_safetensors fuzz_tokenizer fuzz_rollout_reader fuzz_lerobot_config); fi
BUILD_DIR=${GUARD_FUZZ_BUILD_DIR:-build-fuzz}

# The same lock as the other builds on this machine, so two builds never share the cores.
LOCK=/tmp/guard-build.lock
locked() { if command -v flock >/dev/null; then flock "$LOCK" "$@"; else "$@"; fi; }

if [ ! -f "$BUILD_DIR/build.ninja" ]; then
  launcher=()
  if command -v ccache >/dev/null; then
    launcher=(-DCMAKE_C_COMPILER_LAUNCHER=ccache -DCMAKE_CXX_COMPILER_LAUNCHER=ccache)
  fi
  CC=clang CXX=clang++ cmake -S fuzz -B "$BUILD_DIR" -G Ninja "${launcher[@]}" >/dev/null
fi
t0=$(date +%s)
locked cmake --build "$BUILD_DIR" -j"$(nproc)" --target "${TARGETS[@]}"
echo "fuzz: built ${TARGETS[*]} in $(( $(date +%s) - t0 )) s"

WORK=$(mktemp -d "${TMPDIR:-/tmp}/guard-fuzz.XXXXXX")
# The harnesses write each input to a file (the readers take paths): in RAM, removed at exit.
SCRATCH=$(mktemp -d /dev/shm/guard-fuzz.XXXXXX 2>/dev/null || mktemp -d "${TMPDIR:-/tmp}/guard-fuzz-scratch.XXXXXX")
trap 'rm -rf "$SCRATCH"' EXIT
export GUARD_FUZZ_TMPDIR=$SCRATCH
export ASAN_OPTIONS=${ASAN_OPTIONS:-halt_on_error=1:detect_leaks=1:detect_stack_use_after_return=1:strict_string_checks=1}
export UBSAN_OPTIONS=${UBSAN_OPTIONS:-halt_on_error=1:print_stacktrace=1}

failed=()
summary=()
for t in "${TARGETS[@]}"; do
  bin="$ROOT/$BUILD_DIR/$t"
  dir="$WORK/$t"
  mkdir -p "$dir/corpus"
  if [ -d "fuzz/corpus/$t" ]; then cp -r "fuzz/corpus/$t/." "$dir/corpus/"; fi
  seeds=$(find "$dir/corpus" -type f | wc -l)

  # 1. Known reproducers (each must now pass).
  if [ -d "fuzz/regressions/$t" ] && [ -n "$(ls -A "fuzz/regressions/$t")" ]; then
    if ! (cd "$dir" && "$bin" -runs=1 -timeout=10 -rss_limit_mb=2048 -malloc_limit_mb=1024 "$ROOT/fuzz/regressions/$t"/* >"$dir/regressions.log" 2>&1); then
      echo "fuzz: $t: FINDING in a regression input (log: $dir/regressions.log):" >&2
      grep -E 'Running:|FINDING|ERROR|SUMMARY|runtime error' "$dir/regressions.log" | head -20 >&2 || true
      echo "fuzz: $t: replay: $BUILD_DIR/$t fuzz/regressions/$t/<file>" >&2
      summary+=("$t: FINDING in fuzz/regressions/$t (not fuzzed further)")
      failed+=("$t")
      continue
    fi
  fi

  # 2. Bounded fuzzing. fuzz_lerobot_config's inputs hold a whole policy folder
  # (config.json, a model header, two processor files and their state files).
  max_len=4096
  if [ "$t" = fuzz_lerobot_config ]; then max_len=8192; fi
  set +e
  (cd "$dir" && "$bin" -seed="${GUARD_FUZZ_SEED:-1}" -max_total_time="$SECS" -timeout=10 -rss_limit_mb=2048 -malloc_limit_mb=1024 \
      -max_len="$max_len" -print_final_stats=1 -artifact_prefix="$dir/" "$dir/corpus" >"$dir/fuzz.log" 2>&1)
  rc=$?
  set -e
  execs=$(awk '/stat::number_of_executed_units/ {print $2}' "$dir/fuzz.log" | tail -1)
  rate=$(awk '/stat::average_exec_per_sec/ {print $2}' "$dir/fuzz.log" | tail -1)
  # (|| true: a seed that fails before libFuzzer prints coverage must reach the report below, not end the script)
  cov=$(grep -oE 'cov: [0-9]+' "$dir/fuzz.log" | tail -1 | awk '{print $2}' || true)
  units=$(find "$dir/corpus" -type f | wc -l)
  line="$t: ${execs:-?} executions in ${SECS} s (${rate:-?}/s), coverage ${cov:-?} edges, corpus $seeds -> $units"
  artifacts=$(find "$dir" -maxdepth 1 -type f \( -name 'crash-*' -o -name 'leak-*' -o -name 'timeout-*' \
                                               -o -name 'oom-*' -o -name 'slow-unit-*' \) | sort)
  if [ "$rc" -ne 0 ] || [ -n "$artifacts" ]; then
    echo "fuzz: $t: FINDING (exit $rc)" >&2
    grep -E 'FINDING|ERROR: |SUMMARY|runtime error|==ERROR|out-of-memory|timeout' "$dir/fuzz.log" | head -20 >&2 || true
    for a in $artifacts; do echo "fuzz: $t: reproducer $a  (replay: $BUILD_DIR/$t $a)" >&2; done
    echo "fuzz: $t: full log $dir/fuzz.log" >&2
    failed+=("$t")
    line="$line  FINDING"
  fi
  summary+=("$line")
  echo "fuzz: $line"
done

echo "fuzz: summary"
for l in "${summary[@]}"; do echo "  $l"; done
if [ "${#failed[@]}" -gt 0 ]; then
  echo "fuzz: FAILED: ${failed[*]} (work dir kept: $WORK)" >&2
  exit 1
fi
if [ -z "${GUARD_FUZZ_KEEP:-}" ]; then rm -rf "$WORK"; else echo "fuzz: work dir $WORK"; fi
echo "fuzz: no findings"
