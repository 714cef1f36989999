"""The Python hook's overhead over the C++ path, on the shipped policy (docs/python.md).

    PYTHONPATH=build/python OMP_NUM_THREADS=1 /usr/bin/python3 examples/python/bench_hook_overhead.py \
        --detector DIR [--chunks 20] [--json out.json]

Per chunk generation, median over --chunks chunks after 3 warm-up chunks, one libtorch thread:
  cpp_plain      guard.SmolVLA.generate: prefix + 10 Euler steps, no GUARD
  cpp_guard      prefix + guard.Monitor.step(policy.expert, ...): the C++ path (GUARD samples the
                 chunk in its saliency pass, probes and scores it; every velocity call in C++)
  hook_plain     the same policy behind LeRobot's interface (cpp_policy_as_lerobot.py), hook disabled:
                 what a LeRobot-style loop pays without GUARD (prefix + 10 denoise_step calls via Python)
  hook_guard     the same with guard.lerobot.attach: the policy samples its chunk, then the hook
                 runs the monitor with denoise_step as the velocity (every velocity call goes
                 through Python: the cache rebuilt in the policy's form, the attention captured)
  cpp_prefix     the prefix pass alone
overhead = hook_guard / cpp_guard. The GUARD step: C++ cpp_guard - cpp_prefix (its saliency pass is
the chunk), hook hook_guard - hook_plain (after the policy sampled its own chunk, hook_plain - cpp_prefix).
Both paths give the same stream (max |feature difference| printed).
"""

import argparse
import json
import os
import statistics
import sys
import time

import torch

import guard
import guard.lerobot

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
from cpp_policy_as_lerobot import CppSmolVLAPolicy  # noqa: E402

SHIPPED = os.path.join(HERE, "..", "..", "assets", "policy", "smolvla_tabletop_small")
TASK = "put the red cube in the bowl"


def observation(p, i):
    g = torch.Generator().manual_seed(i)
    return {"images": [torch.rand(1, 3, p.image_size, p.image_size, generator=g) for _ in range(p.n_cameras)],
            "img_masks": [torch.ones(1, dtype=torch.bool) for _ in range(p.n_cameras)],
            "state": torch.randn(1, p.state_dim, generator=g) * 0.1, "task": TASK,
            "noise": torch.randn(1, p.chunk_size, p.max_action_dim, generator=g)}


def median_ms(fn, observations, warmup=3):
    for o in observations[:warmup]:
        fn(o)
    times = []
    for o in observations[warmup:]:
        t0 = time.perf_counter()
        fn(o)
        times.append(1e3 * (time.perf_counter() - t0))
    return statistics.median(times), times


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--detector", required=True)
    ap.add_argument("--policy", default=SHIPPED)
    ap.add_argument("--chunks", type=int, default=20)
    ap.add_argument("--json")
    args = ap.parse_args()
    torch.set_num_threads(1)

    p = guard.SmolVLA.load(args.policy)
    bundle = guard.DetectorBundle.load(args.detector)
    obs = [observation(p, i) for i in range(args.chunks + 3)]

    def cpp_prefix(o):
        p.encode(o["images"], TASK, o["state"])

    def cpp_plain(o):
        p.generate(o["images"], TASK, o["state"], o["noise"])

    mon = guard.Monitor(bundle)
    mon.reset(0)
    cpp_features = []

    def cpp_guard(o):
        cache = p.encode(o["images"], TASK, o["state"])["cache"]
        cpp_features.append(list(mon.step(p.expert, cache, o["noise"]).features))

    lerobot_like = CppSmolVLAPolicy(p)
    hook = guard.lerobot.attach(lerobot_like, bundle=bundle, episode_seed=0)

    def hook_chunk(o):
        tokens, mask = p.tokenize(TASK)
        lerobot_like.model.sample_actions(o["images"], o["img_masks"], tokens, mask, o["state"], noise=o["noise"])

    results = {}
    results["cpp_prefix"], _ = median_ms(cpp_prefix, obs)
    results["cpp_plain"], _ = median_ms(cpp_plain, obs)
    results["cpp_guard"], _ = median_ms(cpp_guard, obs)
    hook.enabled = False
    results["hook_plain"], _ = median_ms(hook_chunk, obs)
    hook.enabled = True
    hook.reset(0)
    results["hook_guard"], _ = median_ms(hook_chunk, obs)
    diff = max(abs(a - b) for fa, fb in zip(cpp_features, hook.history) for a, b in zip(fa, fb))
    results["overhead"] = results["hook_guard"] / results["cpp_guard"]
    results["guard_step_cpp"] = results["cpp_guard"] - results["cpp_prefix"]      # yields the chunk too
    results["guard_step_hook"] = results["hook_guard"] - results["hook_plain"]     # after the policy's own chunk
    results["policy_sampling_python"] = results["hook_plain"] - results["cpp_prefix"]
    results["max_feature_diff"] = diff
    results["chunks"] = args.chunks
    results["policy"] = os.path.abspath(args.policy)
    results["threads"] = torch.get_num_threads()
    for k in ("cpp_prefix", "cpp_plain", "cpp_guard", "hook_plain", "hook_guard"):
        print(f"{k:12s} {results[k]:8.2f} ms per chunk")
    print(f"hook / C++ with GUARD: {results['overhead']:.2f}x; the GUARD step: C++ {results['guard_step_cpp']:.2f} ms "
          f"(its saliency pass is the chunk), hook {results['guard_step_hook']:.2f} ms after the policy's own "
          f"sampling of {results['policy_sampling_python']:.2f} ms; max |feature diff| {diff:.2e}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1)


if __name__ == "__main__":
    main()
