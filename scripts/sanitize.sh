#!/usr/bin/env bash
# Sanitizer leg: the torch-free unit tests (tests/io, tests/sim) built with
# ASan + UBSan (-fno-sanitize-recover=undefined) in build-fuzz, run with
# halt_on_error=1 and leak detection; fails on any failing test or sanitizer report.
#
#   bash scripts/sanitize.sh            # build + ctest -L sanitize (the slow test excluded)
#   GUARD_SANITIZE_SLOW=1 bash scripts/sanitize.sh   # include tests labelled slow
#
# A full sanitizer build of everything (GUARD_SANITIZE=ON at the top level) also
# compiles the libtorch areas and takes far too long on 2 cores for CI; the tests
# that link libtorch are not part of this leg.
set -euo pipefail
cd "$(dirname "$0")/.."
BUILD_DIR=${GUARD_FUZZ_BUILD_DIR:-build-fuzz}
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
locked cmake --build "$BUILD_DIR" -j"$(nproc)"
t1=$(date +%s)
echo "sanitize: built in $((t1 - t0)) s"

# Leaks of the system's OpenGL/EGL stack (Mesa, not our code) are suppressed;
# everything else is fatal.
SUPP=$(mktemp "${TMPDIR:-/tmp}/guard-lsan.XXXXXX")
trap 'rm -f "$SUPP"' EXIT
cat >"$SUPP" <<'EOF'
leak:libEGL_mesa
leak:libGLX_mesa
leak:libgallium
leak:libglapi
leak:libLLVM
leak:libEGL.so
leak:libGLdispatch
leak:libdrm
EOF
export ASAN_OPTIONS=${ASAN_OPTIONS:-halt_on_error=1:detect_leaks=1:abort_on_error=1:strict_string_checks=1:detect_stack_use_after_return=1}
export UBSAN_OPTIONS=${UBSAN_OPTIONS:-halt_on_error=1:print_stacktrace=1}
export LSAN_OPTIONS=${LSAN_OPTIONS:-suppressions=$SUPP:print_suppressions=0}

exclude=(-LE slow)
if [ -n "${GUARD_SANITIZE_SLOW:-}" ]; then exclude=(); fi
ctest --test-dir "$BUILD_DIR" -L sanitize "${exclude[@]}" --output-on-failure -j"$(nproc)" --timeout 600
echo "sanitize: tests ran in $(( $(date +%s) - t1 )) s"
