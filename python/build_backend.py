"""PEP 517 backend of pyproject.toml: setuptools' own, imported from the installing environment.

pip runs a backend in an isolated environment that sees neither the installed torch (which the
extension must be built against) nor, offline, any setuptools. This module asks the installing
interpreter, without pip's isolation overlay, for its import path and appends it, so that
setuptools and torch resolve to the ones the module will run with; then it is setuptools.build_meta.
"""

import os
import subprocess
import sys

_env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONNOUSERSITE", "PYTHONHOME")}
_paths = subprocess.run([sys.executable, "-c", "import sys; print('\\n'.join(p for p in sys.path if p))"],
                        env=_env, stdout=subprocess.PIPE, text=True, check=True).stdout.split("\n")
for _p in _paths:
    if _p and _p not in sys.path:
        sys.path.append(_p)

from setuptools import build_meta as _meta  # noqa: E402
from setuptools.build_meta import *  # noqa: E402,F401,F403


def get_requires_for_build_wheel(config_settings=None):
    return []  # nothing to fetch: setuptools and torch come from the installing environment


def get_requires_for_build_sdist(config_settings=None):
    return []


def get_requires_for_build_editable(config_settings=None):
    return []


build_wheel = _meta.build_wheel
build_sdist = _meta.build_sdist
