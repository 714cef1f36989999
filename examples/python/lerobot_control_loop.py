"""GUARD in a LeRobot control loop: the lines marked `# GUARD` are all a LeRobot user adds.

    PYTHONPATH=build/python /usr/bin/python3 examples/python/lerobot_control_loop.py --detector DIR
                                                        [--policy lerobot/smolvla_base] [--episodes 2]

With LeRobot installed, --policy names a SmolVLA or Pi0 checkpoint (hub id or folder) and the
loop is LeRobot's. Without it (as on this machine: LeRobot cannot be installed here), the script
runs the same loop on the shipped C++ policy behind LeRobot's interface
(examples/python/cpp_policy_as_lerobot.py) with random camera frames. Either way the episodes'
GUARD streams are written to rollouts_from_python.h5, which `guard check-rollouts` and
`guard evaluate` read (a real loop records success from its environment; here it is made up).
DIR: a detector folder (`guard fit-detector --out DIR`).
"""

import argparse
import os
import sys

import torch

import guard          # GUARD
import guard.lerobot  # GUARD

HERE = os.path.dirname(os.path.abspath(__file__))
SHIPPED = os.path.join(HERE, "..", "..", "assets", "policy", "smolvla_tabletop_small")


def load_policy(name):
    try:  # LeRobot's own policy objects (SmolVLA or Pi0)
        if "pi0" in name:
            from lerobot.policies.pi0.modeling_pi0 import PI0Policy as Policy
        else:
            from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy as Policy
        policy = Policy.from_pretrained(name)
        return policy, None
    except ImportError:
        sys.path.insert(0, HERE)
        from cpp_policy_as_lerobot import CppSmolVLAPolicy
        cpp = guard.SmolVLA.load(SHIPPED)
        print(f"LeRobot is not installed: the shipped C++ policy behind LeRobot's interface ({SHIPPED})")
        return CppSmolVLAPolicy(cpp), cpp


def random_observation(cpp, step):
    g = torch.Generator().manual_seed(step)
    return {"images": [torch.rand(1, 3, cpp.image_size, cpp.image_size, generator=g) for _ in range(cpp.n_cameras)],
            "img_masks": [torch.ones(1, dtype=torch.bool) for _ in range(cpp.n_cameras)],
            "state": torch.randn(1, cpp.state_dim, generator=g) * 0.1, "task": "put the red cube in the bowl"}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--detector", required=True, help="detector folder (guard fit-detector --out)")
    ap.add_argument("--policy", default="lerobot/smolvla_base")
    ap.add_argument("--episodes", type=int, default=2)
    ap.add_argument("--steps", type=int, default=24, help="control steps per episode")
    ap.add_argument("--out", default="rollouts_from_python.h5")
    args = ap.parse_args()

    policy, cpp = load_policy(args.policy)
    if cpp is None:
        raise SystemExit("LeRobot is installed: feed your environment's observations through the policy's "
                         "preprocessor where this script calls random_observation (docs/python.md, the hook)")
    hook = guard.lerobot.attach(policy, args.detector, episode_seed=0)      # GUARD
    episodes = []
    for episode in range(args.episodes):
        policy.reset()                                   # LeRobot's episode start; resets the hook too
        chunks_seen = 0
        for step in range(args.steps):
            batch = random_observation(cpp, 1000 * episode + step)  # your env's observation, preprocessed
            action = policy.select_action(batch)        # unchanged: the policy's own action
            if len(hook.history) > chunks_seen:          # GUARD: a new chunk was generated and monitored
                chunks_seen = len(hook.history)
                print(f"episode {episode} chunk {chunks_seen - 1}: score {hook.score:.3f} band {hook.band:.3f} "
                      f"alarm {hook.alarm}  S={hook.features[0]:.3f} E={hook.features[2]:.3f}")
                if hook.alarm:                           # GUARD: q_t > tau_t after calibration
                    print("  GUARD alarm: stop, slow down or ask for help here")
            # env.step(action) in a real loop
        episodes.append({"task": "put_cube_in_bowl", "success": episode % 2 == 0,           # from your env
                         "features": hook.history, "n_action_steps": policy.config.n_action_steps,
                         "monitor_q": hook.scores, "monitor_tau": hook.bands, "monitor_alarm": hook.alarms})
    n = guard.write_rollouts(args.out, episodes, probe=hook.bundle.probe)     # for guard evaluate / fit-detector
    print(f"wrote {n} episodes to {args.out} (guard check-rollouts {args.out})")


if __name__ == "__main__":
    main()
