"""Shared set-up of the Python tests (run by ctest as python.pytest, or by hand:
PYTHONPATH=build/python /usr/bin/python3 -m pytest tests/python)."""

import os
import subprocess
import sys

import numpy as np
import pytest

HERE = os.path.dirname(os.path.abspath(__file__))
SOURCE_DIR = os.environ.get("GUARD_SOURCE_DIR", os.path.abspath(os.path.join(HERE, "..", "..")))
BUILD_DIR = os.environ.get("GUARD_BUILD_DIR", os.path.join(SOURCE_DIR, "build"))
if not any(os.path.isdir(os.path.join(p, "guard")) for p in sys.path if p):
    sys.path.insert(0, os.path.join(BUILD_DIR, "python"))
sys.path.insert(0, HERE)  # standins.py

import guard  # noqa: E402

GUARD_CLI = os.path.join(BUILD_DIR, "apps", "guard", "guard")
SHIPPED_POLICY = os.path.join(SOURCE_DIR, "assets", "policy", "smolvla_tabletop_small")

# the probe settings of the synthetic rollouts and of the detector fitted on them
TEST_PROBE = dict(calib_start=0, calib_end=1, rho_vis=0.34, rho_lang=0.34)


def synthetic_episodes(n_tasks=4, per_task=10, T=10, seed=0, baselines=True):
    """Episodes whose GUARD stream separates failures (S, E lower, G higher) from successes,
    with every baseline input SAFE and STAC read (pre_velocity; action and ee samples)."""
    rng = np.random.default_rng(seed)
    out = []
    for task in range(n_tasks):
        for e in range(per_task):
            fail = e % 2 == 1
            x = rng.normal(0.0, 0.3, size=(T, 7))
            x[:, 0] += 1.0 - 0.6 * fail
            x[:, 1] += 0.5
            x[:, 2] += 1.2 - 0.5 * fail
            x[:, 3] += 0.2 + 0.4 * fail
            x[:, 4] = np.abs(x[:, 4])
            x[:, 5] = (np.arange(T) <= 1).astype(float)        # c: the calibration window 0..1
            x[:, 6] = (rng.random(T) < (0.5 if fail else 0.1)).astype(float) * (1 - x[:, 5])
            ep = {"task": f"task_{task}", "success": not fail, "features": x, "n_action_steps": 2,
                  "instruction": f"do task {task}", "seed": 1000 * task + e,
                  "kinds": np.array([0, 0, 0, 1, 1, 2], dtype=np.uint8),
                  "saliency": rng.random((T, 6))}
            if baselines:
                H, B = 5, 3
                ep["prefix_embedding"] = rng.normal(size=(T, 8)) + fail
                ep["pre_velocity"] = rng.normal(size=(T, 2, 6)) + 0.5 * fail
                ep["executed_chunk"] = rng.uniform(-1, 1, size=(T, H, 4))
                spread = 0.1 + 0.4 * fail
                ep["action_samples"] = np.clip(ep["executed_chunk"][:, None] + rng.normal(0, spread, size=(T, B, H, 4)), -1, 1)
                ep["ee_samples"] = np.cumsum(ep["action_samples"][..., :3], axis=2) * 0.015
                ep["tcp"] = rng.normal(size=(T, 3))
            out.append(ep)
    return out


def run_cli(*args, timeout=120):
    """Runs the guard CLI; returns the CompletedProcess (stdout+stderr text), failing the test on rc != 0."""
    p = subprocess.run([GUARD_CLI, *args], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                       timeout=timeout, env=dict(os.environ, OMP_NUM_THREADS="1"))
    assert p.returncode == 0, f"guard {' '.join(args)} failed ({p.returncode}):\n{p.stdout[-3000:]}"
    return p


@pytest.fixture(scope="session")
def synthetic_rollouts(tmp_path_factory):
    path = str(tmp_path_factory.mktemp("rollouts") / "synthetic.h5")
    guard.write_rollouts(path, synthetic_episodes(), probe=guard.ProbeConfig(**TEST_PROBE))
    return path


@pytest.fixture(scope="session")
def detector_dir(synthetic_rollouts, tmp_path_factory):
    """A detector folder fitted by `guard fit-detector` on rollouts written from Python."""
    if not os.access(GUARD_CLI, os.X_OK):
        pytest.skip(f"{GUARD_CLI} not built")
    out = str(tmp_path_factory.mktemp("detector") / "det")
    run_cli("fit-detector", "--rollouts", synthetic_rollouts, "--out", out, "--quick", "--guard-budget", "1")
    return out
