#!/usr/bin/env bash
# Installs GUARD from build/ into build/install, fits a small detector on rollouts
# of the shipped policy, builds examples/monitor_loop against the installed
# package (find_package(guard)) and runs one monitored episode with it. Fails
# when any step fails or the episode summary is missing.
#
#   bash scripts/example_consumer.sh     (after scripts/setup.sh)
set -euo pipefail
cd "$(dirname "$0")/.."
BUILD=${GUARD_BUILD_DIR:-build}
WORK=$BUILD/example_consumer
PREFIX=$BUILD/install
POLICY=assets/policy/smolvla_tabletop_small
GUARD=$BUILD/apps/guard/guard
rm -rf "$WORK" "$PREFIX"
mkdir -p "$WORK"
t0=$(date +%s)
cmake --install "$BUILD" --prefix "$PREFIX" >/dev/null
echo "example: installed into $PREFIX"
# rollouts of two tasks where the shipped policy both succeeds and fails, the default variant only
"$GUARD" rollout --policy "$POLICY" --tasks press_button,pick_place_plate --episodes 8 --samples 0 \
  --variants kv_top_10 --n-action-steps 4 --out "$WORK/rollouts.h5" 2>"$WORK/rollout.log"
"$GUARD" fit-detector --rollouts "$WORK/rollouts.h5" --out "$WORK/detector" --quick --guard-budget 2 \
  --min-monitored 2 2>"$WORK/fit.log" | tee "$WORK/fit.txt"
CC="ccache clang" CXX="ccache clang++" cmake -S examples/monitor_loop -B "$WORK/build" -G Ninja \
  -DCMAKE_PREFIX_PATH="$(pwd)/$PREFIX" >"$WORK/configure.log"
cmake --build "$WORK/build" >"$WORK/build.log"
"$WORK/build/monitor_loop" "$POLICY" "$WORK/detector" press_button 0 | tee "$WORK/episode.txt" | tail -3
grep -q "^episode: task press_button, [0-9]* chunk steps" "$WORK/episode.txt"
echo "example: consumer built against the installed package and ran one monitored episode in $(( $(date +%s) - t0 )) s"
