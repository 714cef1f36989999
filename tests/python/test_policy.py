"""The C++ SmolVLA from Python on the shipped policy, and the LeRobot hook on it: the hook's stream
(saliency through Python into the C++ expert, the cache in both LeRobot forms) equals the C++
monitor's on the C++ expert."""

import os
import sys

import pytest
import torch

import guard
import guard.lerobot
from conftest import SHIPPED_POLICY, SOURCE_DIR

sys.path.insert(0, os.path.join(SOURCE_DIR, "examples", "python"))
from cpp_policy_as_lerobot import CppSmolVLAPolicy  # noqa: E402

TASK = "put the red cube in the bowl"


@pytest.fixture(scope="module")
def policy():
    if not os.path.isdir(SHIPPED_POLICY):
        pytest.skip("no shipped policy")
    return guard.SmolVLA.load(SHIPPED_POLICY)


def obs(p, seed):
    g = torch.Generator().manual_seed(seed)
    return {"images": [torch.rand(1, 3, p.image_size, p.image_size, generator=g) for _ in range(p.n_cameras)],
            "img_masks": [torch.ones(1, dtype=torch.bool) for _ in range(p.n_cameras)],
            "state": torch.randn(1, p.state_dim, generator=g) * 0.1, "task": TASK,
            "noise": torch.randn(1, p.chunk_size, p.max_action_dim, generator=g)}


def test_generate_equals_encode_then_sample(policy):
    o = obs(policy, 0)
    actions, chunk = policy.generate(o["images"], TASK, o["state"], o["noise"])
    out = policy.encode(o["images"], TASK, o["state"])
    assert torch.equal(chunk, guard.sample_flow(policy.expert, out["cache"], o["noise"], policy.num_steps))
    assert actions.shape == (1, policy.chunk_size, policy.action_dim)
    assert torch.allclose(actions, policy.unnormalize_actions(chunk), atol=0, rtol=0)
    tokens, mask = policy.tokenize(TASK)
    again = policy.encode_tokens(o["images"], tokens, mask, o["state"])["cache"]
    assert all(torch.equal(a, b) for a, b in zip(again.keys, out["cache"].keys))
    c = out["cache"]
    assert c.n_positions == 2 * 16 + tokens.shape[1] + 1 and c.kinds[-1] == guard.TokenKind.other


@pytest.mark.parametrize("form", ["dynamic", "dict"])
def test_hook_on_the_shipped_policy_equals_the_cpp_monitor(policy, detector_dir, form):
    bundle = guard.DetectorBundle.load(detector_dir)
    lerobot_like = CppSmolVLAPolicy(policy, form)
    hook = guard.lerobot.attach(lerobot_like, bundle=bundle, episode_seed=3)
    mon = guard.Monitor(bundle)
    mon.reset(3)
    for c in range(3):
        o = obs(policy, 10 + c)
        for _ in range(lerobot_like.config.n_action_steps):
            lerobot_like.select_action(o)
        cache = policy.encode(o["images"], TASK, o["state"])["cache"]
        ref = mon.step(policy.expert, cache, o["noise"])
        assert hook.last_cache.kinds == cache.kinds
        assert hook.features == pytest.approx(list(ref.features), abs=1e-5, rel=1e-5)
        assert hook.score == pytest.approx(ref.score, abs=1e-5)
        assert hook.chunk_max_diff < 1e-5
    hook.detach()
