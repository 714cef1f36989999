"""guard.write_rollouts: a rollout file written from Python from scratch is read back by the C++
reader exactly, passes `guard check-rollouts` (when the CLI has it) and `guard evaluate
--methods guard,safe_mlp,stac`, and feeds `guard fit-detector` (the detector_dir fixture)."""

import json
import math
import os
import subprocess

import numpy as np
import pytest
import torch

import guard
from conftest import GUARD_CLI, TEST_PROBE, run_cli, synthetic_episodes


def test_the_cpp_reader_reads_back_what_python_wrote(tmp_path):
    eps = synthetic_episodes(n_tasks=2, per_task=3, T=6, seed=1)
    path = str(tmp_path / "r.h5")
    assert guard.write_rollouts(path, eps, probe=guard.ProbeConfig(**TEST_PROBE)) == 6
    back = guard.read_episodes(path)
    assert [b["name"] for b in back] == [f"ep_{i:05d}" for i in range(6)]
    for e, b in zip(eps, back):
        assert b["task_name"] == e["task"] and b["success"] == e["success"] and b["n_chunks"] == 6
        assert b["task_id"] == int(e["task"].split("_")[1]) and b["instruction"] == e["instruction"]
        assert b["seed"] == e["seed"] and b["n_action_steps"] == 2 and b["length"] == 12
        assert torch.equal(b["variants"]["kv_top_10"]["features"], torch.tensor(e["features"], dtype=torch.float64))
        assert torch.equal(b["kinds"], torch.tensor(e["kinds"]))
        for key, name in (("saliency", "saliency"), ("prefix_embedding", "prefix_embedding"),
                          ("pre_velocity", "pre_velocity"), ("executed_chunk", "executed_chunk"),
                          ("sampled_chunks", "action_samples"), ("sampled_ee", "ee_samples"), ("tcp", "tcp")):
            assert torch.equal(b[key], torch.tensor(np.asarray(e[name], dtype=np.float32))), key
    # the streams every detector reads
    ds = guard.read_rollout_dataset(path)
    assert ds["variants"] == ["kv_top_10"] and ds["task_names"] == ["task_0", "task_1"]
    for e, r in zip(eps, ds["rollouts"]):
        x = torch.tensor(e["features"], dtype=torch.float32)
        assert r["failed"] == (not e["success"])
        assert torch.equal(r["streams"]["guard"], x)
        assert torch.equal(r["calib"], x[:, 5].to(torch.uint8)) and torch.equal(r["lse"], x[:, 6].to(torch.uint8))
        assert r["streams"]["action_samples"].shape == (6, 3, 5, 4)
        assert r["streams"]["pre_velocity"].shape == (6, 2, 1, 6)


def test_the_file_goes_through_check_rollouts_and_evaluate(synthetic_rollouts, tmp_path):
    cli_help = subprocess.run([GUARD_CLI, "--help"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True).stdout
    has_check = "check-rollouts" in cli_help
    if has_check:
        out = run_cli("check-rollouts", synthetic_rollouts).stdout
        assert "40" in out and "kv_top_10" in out
        feeds = [line for line in out.splitlines() if "feed" in line]
        assert not feeds or all(m in feeds[0] for m in ("guard", "safe_mlp", "stac"))
    out_dir = str(tmp_path / "eval")
    run_cli("evaluate", "--rollouts", synthetic_rollouts, "--out", out_dir, "--methods", "guard,safe_mlp,stac",
            "--quick", "--splits", "2", "--unseen-per-split", "1", "--budget", "1", "--guard-budget", "1",
            "--no-ablations", "--no-figures", "--bootstrap", "50", "--eval-jobs", "1")
    res = json.load(open(os.path.join(out_dir, "results.json")))
    assert sorted(res["methods"]) == ["guard", "safe_mlp", "stac"]
    assert res["dataset"]["episodes"] == 40
    for m in ("guard", "safe_mlp", "stac"):
        unseen = res["methods"][m]["mean"]["unseen"]
        assert unseen["n"] == 10 and math.isfinite(unseen["within_task_auc"])
    # the synthetic failures are visible in GUARD's stream and in SAFE's inputs; STAC reads its samples
    assert res["methods"]["guard"]["mean"]["unseen"]["within_task_auc"] > 0.7
    assert res["methods"]["safe_mlp"]["mean"]["unseen"]["within_task_auc"] > 0.7
    assert res["methods"]["stac"]["mean"]["unseen"]["within_task_auc"] != 0.5
    if not has_check:
        pytest.skip("guard check-rollouts is not in this build's CLI: evaluate passed, check-rollouts not run")


def test_fit_detector_reads_the_probe_settings_written_from_python(detector_dir):
    bundle = guard.DetectorBundle.load(detector_dir)
    assert (bundle.probe.calib_start, bundle.probe.calib_end) == (0, 1)
    assert bundle.probe.rho_vis == pytest.approx(0.1)  # kv_top_10's rho, from the variant's name
    assert bundle.detector.n_features == 7
    assert guard.Detector.load(detector_dir).n_features == 7


def test_writer_errors_name_the_episode_and_field(tmp_path):
    path = str(tmp_path / "bad.h5")
    good = synthetic_episodes(n_tasks=1, per_task=2, T=4, baselines=False)
    with pytest.raises(ValueError, match="episode 1: missing 'success'"):
        guard.write_rollouts(path, [good[0], {k: v for k, v in good[1].items() if k != "success"}])
    bad = dict(good[1], features=np.full((4, 7), np.nan))
    with pytest.raises(ValueError, match="episode 1.*NaN"):
        guard.write_rollouts(path, [good[0], bad])
    bad = dict(good[1], saliency=np.zeros((3, 6)))
    with pytest.raises(ValueError, match="episode 1: saliency has 3 rows"):
        guard.write_rollouts(path, [good[0], bad])
    bad = dict(good[1], task_id=0)
    with pytest.raises(ValueError, match="task_id given here but not for earlier"):
        guard.write_rollouts(path, [good[0], bad])
    with pytest.raises(ValueError, match="task id 0 is named"):
        guard.write_rollouts(path, [dict(good[0], task_id=0), dict(good[1], task="other", task_id=0)])
    with pytest.raises(ValueError, match="calibration flag"):
        x = np.array(good[0]["features"])
        x[0, 5] = 0.5
        guard.write_rollouts(path, [dict(good[0], features=x)])


def test_a_file_without_baseline_inputs_still_feeds_guard(tmp_path):
    path = str(tmp_path / "guard_only.h5")
    guard.write_rollouts(path, synthetic_episodes(baselines=False), probe=guard.ProbeConfig(**TEST_PROBE))
    ds = guard.read_rollout_dataset(path, baselines=False)
    assert len(ds["rollouts"]) == 40
    run_cli("evaluate", "--rollouts", path, "--out", str(tmp_path / "eval"), "--methods", "guard", "--quick",
            "--splits", "2", "--unseen-per-split", "1", "--guard-budget", "1", "--no-ablations", "--no-figures",
            "--bootstrap", "20", "--eval-jobs", "1")


def test_the_hooks_streams_are_written_and_read_back(detector_dir, tmp_path):
    import standins
    import guard.lerobot

    policy = standins.Policy("smolvla", "dynamic", seed=8)
    hook = guard.lerobot.attach(policy, detector_dir)
    episodes = []
    for e in range(2):
        policy.reset()
        for c in range(3):
            for _ in range(policy.config.n_action_steps):
                policy.select_action(standins.observation(10 * e + c))
        episodes.append({"task": "stand_in", "success": e == 0, "features": hook.history, "n_action_steps": 2,
                         "monitor_q": hook.scores, "monitor_tau": hook.bands, "monitor_alarm": hook.alarms})
    path = str(tmp_path / "hook.h5")
    guard.write_rollouts(path, episodes, probe=hook.bundle.probe)
    for ep, back in zip(episodes, guard.read_episodes(path)):
        assert torch.equal(back["variants"]["kv_top_10"]["features"], torch.tensor(ep["features"], dtype=torch.float64))
        assert torch.equal(back["monitor_q"], torch.tensor(ep["monitor_q"], dtype=torch.float64))
        tau = torch.tensor(ep["monitor_tau"], dtype=torch.float64)
        assert torch.equal(torch.isnan(back["monitor_tau"]), torch.isnan(tau))
        assert torch.equal(back["monitor_tau"].nan_to_num(-1), tau.nan_to_num(-1))
        assert back["monitor_alarm"].tolist() == ep["monitor_alarm"]
    cli_help = subprocess.run([GUARD_CLI, "--help"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True).stdout
    if "check-rollouts" in cli_help:
        run_cli("check-rollouts", path, "--methods", "guard")
