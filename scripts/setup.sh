#!/usr/bin/env bash
# Installs every build and run dependency of GUARD on Debian 12 (idempotent,
# as root or through sudo), makes sure libtorch runs on OpenBLAS, then
# configures and builds the project in Release under ./build.
#
#   bash scripts/setup.sh            # install + build
#   GUARD_SETUP_NO_BUILD=1 bash scripts/setup.sh   # install only
set -euo pipefail

cd "$(dirname "$0")/.."
SUDO=""
if [ "$(id -u)" -ne 0 ]; then SUDO="sudo"; fi

PACKAGES=(
  # toolchain: clang + lld + ccache + ninja build ~2x faster than g++ alone
  cmake ninja-build clang lld ccache pkg-config
  # numerics: libtorch 1.13 and the OpenBLAS alternative it should run on
  libtorch-dev libopenblas0-openmp
  # tests and benchmarks
  libgtest-dev libgmock-dev libbenchmark-dev
  # CLI, JSON, logging
  libcli11-dev nlohmann-json3-dev libspdlog-dev
  # Pi0's PaliGemma tokenizer (sentencepiece; spm_train for tests' tiny models)
  libsentencepiece-dev sentencepiece
  # rollouts and demonstrations
  libhdf5-dev
  # simulation: MuJoCo 2.2.2 (its CMake config needs libqhull-dev), offscreen EGL on Mesa llvmpipe, PNG
  libmujoco-dev libqhull-dev libegl-dev libegl-mesa0 libgl1-mesa-dri libpng-dev
  # independent reference scripts in tests (Debian's python3-torch, h5py)
  python3-torch python3-h5py python3-numpy
  # the Python module `guard` (pybind11 over the C++ library), its pytest suite, `pip install .` in a venv
  pybind11-dev python3-pybind11 python3-pytest python3-venv
  # guard slurm's test: a single-node Slurm cluster on localhost (scripts/slurm_local.sh)
  slurm-wlm munge
  # figures
  gnuplot-nox
  # libFuzzer for clang 14 (scripts/fuzz.sh: -fsanitize=fuzzer targets in fuzz/, built into build-fuzz)
  libfuzzer-14-dev
)

missing=()
for p in "${PACKAGES[@]}"; do
  if ! dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed"; then
    missing+=("$p")
  fi
done
if [ "${#missing[@]}" -gt 0 ]; then
  echo "setup: installing ${missing[*]}"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}"
else
  echo "setup: all ${#PACKAGES[@]} packages present"
fi

# libtorch calls BLAS through libblas.so.3; the reference BLAS is ~10x slower.
ALT=libblas.so.3-x86_64-linux-gnu
OPENBLAS=/usr/lib/x86_64-linux-gnu/openblas-openmp/libblas.so.3
current=$(update-alternatives --query "$ALT" 2>/dev/null | awk '/^Value:/ {print $2}')
if [ "$current" != "$OPENBLAS" ] && [ -e "$OPENBLAS" ]; then
  echo "setup: switching $ALT from ${current:-none} to $OPENBLAS"
  $SUDO update-alternatives --set "$ALT" "$OPENBLAS"
  $SUDO update-alternatives --set liblapack.so.3-x86_64-linux-gnu /usr/lib/x86_64-linux-gnu/openblas-openmp/liblapack.so.3 || true
  current=$(update-alternatives --query "$ALT" | awk '/^Value:/ {print $2}')
fi
echo "setup: active BLAS (libblas.so.3) -> $current"

if [ -n "${GUARD_SETUP_NO_BUILD:-}" ]; then exit 0; fi

BUILD_DIR=${GUARD_BUILD_DIR:-build}
if [ ! -f "$BUILD_DIR/build.ninja" ]; then
  CC="ccache clang" CXX="ccache clang++" cmake -S . -B "$BUILD_DIR" -G Ninja -DCMAKE_BUILD_TYPE=Release
fi
cmake --build "$BUILD_DIR" -j"$(nproc)"
echo "setup: built into $BUILD_DIR (CLI: $BUILD_DIR/apps/guard/guard)"
