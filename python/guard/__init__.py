"""GUARD from Python: the C++ runtime failure monitor over torch tensors.

    import guard
    cache = guard.KVCache(keys, values, guard.kinds_from_ranges(N, visual=[(0, 128)], language=[(128, 176)]))
    probe = guard.GuardProbe(guard.ProbeConfig())
    probe.reset(episode_seed)
    step = probe.step(head, cache, noise)          # head: a C++ head or guard.PythonHead(module.velocity, H, A)
    x = step.features()                            # [S, B, E, G, theta, c, b]

    bundle = guard.DetectorBundle.load("my_detector")   # guard fit-detector --out my_detector
    monitor = guard.Monitor(bundle)
    monitor.reset(episode_seed)
    s = monitor.step(head, cache, noise)           # s.actions, s.features, s.score, s.band, s.alarm

guard.lerobot.attach(policy, detector_dir) monitors a LeRobot-style SmolVLA / Pi0 policy;
guard.write_rollouts(path, episodes) writes rollouts recorded elsewhere for `guard evaluate`.
See docs/python.md.
"""

import torch  # noqa: F401  (torch's Python types must exist before the extension loads)

from ._core import (  # noqa: F401
    FEATURE_NAMES,
    AnalyticHead,
    AnalyticHeadConfig,
    Detector,
    DetectorBundle,
    FlowActionHead,
    GuardProbe,
    KVCache,
    Monitor,
    MonitorStep,
    ProbeConfig,
    ProbeStep,
    PythonHead,
    SelectionMode,
    SmolVLA,
    TokenKind,
    flow_step_time,
    gaussian_noise,
    load_detector_bundle,
    read_episodes,
    read_rollout_dataset,
    saliency_pass,
    sample_flow,
)
from .layout import kinds_from_ranges  # noqa: F401
from .rollouts import ROLLOUT_FORMAT_VERSION, write_rollouts  # noqa: F401
from . import lerobot  # noqa: F401

__all__ = [
    "FEATURE_NAMES", "AnalyticHead", "AnalyticHeadConfig", "Detector", "DetectorBundle", "FlowActionHead",
    "GuardProbe", "KVCache", "Monitor", "MonitorStep", "ProbeConfig", "ProbeStep", "PythonHead", "SelectionMode",
    "SmolVLA", "TokenKind", "flow_step_time", "gaussian_noise", "load_detector_bundle", "read_episodes",
    "read_rollout_dataset", "saliency_pass", "sample_flow", "kinds_from_ranges", "write_rollouts",
    "ROLLOUT_FORMAT_VERSION", "lerobot",
]
