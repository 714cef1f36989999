"""pip install . : builds guard._core with the project's CMake against the torch that the
installing Python imports (torch.utils.cmake_prefix_path; Debian's python3-torch has none
and uses libtorch-dev's TorchConfig.cmake), then installs the package python/guard.

Build isolation hides the installed torch from a build, which an extension must link against;
the in-tree backend (python/build_backend.py) therefore builds with the installing
environment's own setuptools and torch, so plain `pip install .` works offline in a venv made
with --system-site-packages (`pip install --no-build-isolation .` does the same).
Environment: CMAKE_BUILD_PARALLEL_LEVEL (jobs), GUARD_CMAKE_ARGS (extra -D options).
"""

import glob
import os
import shlex
import shutil
import subprocess
import sys

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext

ROOT = os.path.dirname(os.path.abspath(__file__))
BUILD_BASE = os.path.join(ROOT, "build-pip")


def clean_env():
    """The environment without pip's isolation overlay, so subprocesses see the real site-packages."""
    env = dict(os.environ)
    for key in ("PYTHONPATH", "PYTHONNOUSERSITE", "PYTHONHOME", "PIP_BUILD_TRACKER"):
        env.pop(key, None)
    return env


def torch_cmake_dir():
    code = "import os, torch, torch.utils; print(torch.__version__); print(torch.utils.cmake_prefix_path)"
    p = subprocess.run([sys.executable, "-c", code], env=clean_env(), stdout=subprocess.PIPE,
                       stderr=subprocess.STDOUT, text=True)
    if p.returncode != 0:
        raise RuntimeError(f"guard: {sys.executable} cannot import torch, which the extension builds against "
                           f"(install torch, or Debian's python3-torch and a venv with --system-site-packages):\n{p.stdout}")
    version, prefix = p.stdout.split()[-2:]
    config = os.path.join(prefix, "Torch", "TorchConfig.cmake")
    print(f"guard: building against torch {version} ({config if os.path.exists(config) else 'libtorch-dev'})")
    return os.path.dirname(config) if os.path.exists(config) else None


class CMakeBuild(build_ext):
    def build_extension(self, ext):
        build_dir = os.path.join(BUILD_BASE, "cmake")
        env = clean_env()
        args = ["-S", ROOT, "-B", build_dir, "-DCMAKE_BUILD_TYPE=Release", "-DGUARD_BUILD_TESTS=OFF",
                "-DGUARD_BUILD_BENCH=OFF", "-DGUARD_BUILD_APPS=OFF", "-DGUARD_BUILD_PYTHON=ON",
                "-DGUARD_REQUIRE_PYTHON=ON", f"-DPython3_EXECUTABLE={sys.executable}"]
        torch_dir = torch_cmake_dir()
        if torch_dir:
            args.append(f"-DTorch_DIR={torch_dir}")
        if shutil.which("ninja") and not os.path.exists(os.path.join(build_dir, "CMakeCache.txt")):
            args += ["-G", "Ninja"]
        if "CXX" not in env and shutil.which("clang++"):  # the project's compiler (docs: ~2x faster builds)
            env["CC"], env["CXX"] = "clang", "clang++"
        if shutil.which("ccache"):
            args += ["-DCMAKE_C_COMPILER_LAUNCHER=ccache", "-DCMAKE_CXX_COMPILER_LAUNCHER=ccache"]
        args += shlex.split(env.get("GUARD_CMAKE_ARGS", ""))
        subprocess.check_call(["cmake", *args], env=env)
        jobs = env.get("CMAKE_BUILD_PARALLEL_LEVEL", str(os.cpu_count() or 2))
        subprocess.check_call(["cmake", "--build", build_dir, "--target", "guard_python", "-j", jobs], env=env)
        built = glob.glob(os.path.join(build_dir, "python", "guard", "_core*.so"))
        if len(built) != 1:
            raise RuntimeError(f"guard: expected one _core*.so under {build_dir}/python/guard, found {built}")
        dest = self.get_ext_fullpath(ext.name)
        os.makedirs(os.path.dirname(dest), exist_ok=True)
        shutil.copy2(built[0], dest)


os.makedirs(BUILD_BASE, exist_ok=True)
# name, version and packages: pyproject.toml ([project], [tool.setuptools])
setup(
    ext_modules=[Extension("guard._core", sources=[])],
    cmdclass={"build_ext": CMakeBuild},
    options={"build": {"build_base": BUILD_BASE}, "egg_info": {"egg_base": BUILD_BASE}},
    zip_safe=False,
)
