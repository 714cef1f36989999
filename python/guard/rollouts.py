"""Rollouts recorded in Python (another simulator, a real robot) as a GUARD rollout file.

`write_rollouts(path, episodes)` writes the HDF5 layout that `guard rollout` writes and
`guard check-rollouts` / `guard evaluate` / `guard fit-detector` read (docs/rollout-format.md,
docs/rollout.md), with h5py only: no policy, no simulator. Each episode is a dict:

  required
    task            str, the task name (task ids are given by first appearance unless task_id is set)
    success         bool
    features        (T, 7) GUARD's stream [S, B, E, G, theta, c, b] of the default variant
                    (e.g. guard.lerobot's handle.history, or guard.Monitor steps' .features),
                    or variants = {name: (T, 7) or {"features", "norms", "selected_visual",
                    "selected_language", "ok"}} for several probe variants
  optional (what the methods need; guard check-rollouts says which methods a file can feed)
    task_id         int (one integer type for every episode; one name per id)
    instruction     str (default: the task name)
    seed            int (default: the episode index)
    length          control steps executed (default T * n_action_steps)
    n_action_steps  actions executed per chunk (default 1)
    kinds           (N) token kinds 0 visual, 1 language, 2 other, 3 padding; saliency (T, N)
    prefix_embedding (T, E)          SAFE, k-NN, Mahalanobis, PCA-KMeans, LogpZO
    pre_velocity    (T, K, W)        SAFE's expert features (chunk mean per flow step)
    action_samples  (T, B, H, 4)     STAC, FIPER: B extra chunks from the same observation
    ee_samples      (T, B, H, 3)     their end-effector positions
    executed_chunk  (T, H, 4)        the chunk sent to the robot
    tcp             (T, 3)           end effector at each chunk step
    timing_ms       (T, 5)
    monitor_q, monitor_tau, monitor_alarm  (T) the online monitor's score, band (NaN while
                    calibrating) and alarms (guard.lerobot's hook.scores / hook.bands / hook.alarms)
Arrays may be torch tensors, numpy arrays or nested lists. Baseline inputs left out are
written with zero width, which the methods that need them refuse by name.
"""

import json
import re

import numpy as np

ROLLOUT_FORMAT = "guard-rollouts"
ROLLOUT_FORMAT_VERSION = 2
FEATURE_COLUMNS = "S,B,E,G,theta,c,b"
NORM_COLUMNS = "r,r-vis,r-lang,r-both"
TIMING_COLUMNS = "sim,encode,sample_saliency,probe,baselines"
DEFAULT_VARIANT = "kv_top_10"


def _array(x, dtype, rank, name, where, rows=None):
    if hasattr(x, "detach"):  # torch.Tensor
        x = x.detach().cpu().numpy()
    a = np.asarray(x, dtype=dtype)
    if a.ndim != rank:
        raise ValueError(f"write_rollouts: {where}: {name} must have rank {rank}, got shape {a.shape}")
    if rows is not None and a.shape[0] != rows:
        raise ValueError(f"write_rollouts: {where}: {name} has {a.shape[0]} rows, the episode has T = {rows}")
    if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
        raise ValueError(f"write_rollouts: {where}: {name} holds NaN or Inf")
    return np.ascontiguousarray(a)


def _variant(v, T, name, where):
    if not isinstance(v, dict):
        v = {"features": v}
    w = f"{where}: variant {name}"
    out = {"features": _array(v["features"], np.float64, 2, "features", w, T)}
    if out["features"].shape[1] != 7:
        raise ValueError(f"write_rollouts: {w}: features must be (T, 7) [{FEATURE_COLUMNS}], got {out['features'].shape}")
    c = out["features"][:, 5]
    if not np.all((c == 0) | (c == 1)):
        raise ValueError(f"write_rollouts: {w}: the calibration flag c (column 5) must be 0 or 1")
    out["norms"] = _array(v.get("norms", np.zeros((T, 4))), np.float64, 2, "norms", w, T)
    out["selected_visual"] = _array(v.get("selected_visual", np.zeros((T, 0))), np.int32, 2, "selected_visual", w, T)
    out["selected_language"] = _array(v.get("selected_language", np.zeros((T, 0))), np.int32, 2, "selected_language", w, T)
    out["ok"] = _array(v.get("ok", np.ones(T)), np.uint8, 1, "ok", w, T)
    return out


def _variant_spec(name, probe, default_variant):
    m = re.fullmatch(r"(kv|emb)_(top|random|least)_(\d+)", name)
    if m:
        return {"name": name, "rho": int(m.group(3)) / 100.0, "selection": m.group(2),
                "embedding_target": m.group(1) == "emb"}
    if name == default_variant:
        return {"name": name, "rho": probe.rho_vis, "selection": probe.selection.name, "embedding_target": False}
    raise ValueError(f"write_rollouts: variant name '{name}' does not say its rho and selection "
                     "(kv_<top|random|least>_<percent>); pass fingerprint= yourself")


def run_fingerprint(probe, variants, suite="external", default_variant=DEFAULT_VARIANT):
    """The run fingerprint `guard fit-detector` reads the probe settings from (a guard.ProbeConfig
    and the variant names)."""
    return {"format_version": ROLLOUT_FORMAT_VERSION, "suite": suite, "writer": "guard.write_rollouts",
            "n_flow_steps": probe.n_flow_steps,
            "probe": {"lambda_p": probe.lambda_p, "gamma": probe.gamma, "mu": probe.mu,
                      "calib_start": probe.calib_start, "calib_end": probe.calib_end, "eps": probe.eps,
                      "saliency_steps": probe.saliency_steps, "seed": probe.seed},
            "variants": [_variant_spec(v, probe, default_variant) for v in variants]}


def write_rollouts(path, episodes, *, probe=None, suite="external", seed=0, default_variant=DEFAULT_VARIANT,
                   fingerprint=None):
    """Writes episodes (a list of dicts, see the module doc) to a new rollout file at path
    (overwritten). Returns the number of episodes written. Every episode must carry the same
    variants; an inconsistency raises ValueError naming the episode and the field.
    probe: the guard.ProbeConfig the streams were computed with (its calibration window, lambda_p,
    ...), recorded in the run fingerprint so that `guard fit-detector` can build a detector whose
    monitor probes the same way; without it the file still evaluates, but fit-detector refuses it."""
    import h5py  # Debian python3-h5py; only the writer needs it

    episodes = list(episodes)
    if not episodes:
        raise ValueError("write_rollouts: no episodes")
    task_ids, names_by_id = {}, {}
    id_type = None
    prepared = []
    variant_order = None
    for i, ep in enumerate(episodes):
        where = f"episode {i}"
        for key in ("task", "success"):
            if key not in ep:
                raise ValueError(f"write_rollouts: {where}: missing '{key}'")
        if ("features" in ep) == ("variants" in ep):
            raise ValueError(f"write_rollouts: {where}: give exactly one of 'features' or 'variants'")
        task = str(ep["task"])
        if "task_id" in ep:
            tid = ep["task_id"]
            if isinstance(tid, bool) or not isinstance(tid, (int, np.integer)):
                raise ValueError(f"write_rollouts: {where}: task_id must be an integer, got {type(tid).__name__}")
            tid = int(tid)
            if id_type is None:
                id_type = "given"
            elif id_type != "given":
                raise ValueError(f"write_rollouts: {where}: task_id given here but not for earlier episodes")
        else:
            if id_type == "given":
                raise ValueError(f"write_rollouts: {where}: task_id missing (earlier episodes give one)")
            id_type = "named"
            tid = task_ids.setdefault(task, len(task_ids))
        if tid < 0:
            raise ValueError(f"write_rollouts: {where}: task_id must be >= 0")
        if names_by_id.setdefault(tid, task) != task:
            raise ValueError(f"write_rollouts: {where}: task id {tid} is named '{names_by_id[tid]}' and '{task}'")
        variants = ep["variants"] if "variants" in ep else {default_variant: ep["features"]}
        first = next(iter(variants.values()))
        feats = first["features"] if isinstance(first, dict) else first
        T = int(np.asarray(feats.detach().cpu() if hasattr(feats, "detach") else feats).shape[0])
        if T < 1:
            raise ValueError(f"write_rollouts: {where}: an episode needs at least one chunk step")
        vs = {name: _variant(v, T, name, where) for name, v in variants.items()}
        if variant_order is None:
            variant_order = list(vs)
            if default_variant not in vs:
                raise ValueError(f"write_rollouts: {where}: no variant '{default_variant}' (guard evaluate's default)")
        elif list(vs) != variant_order:
            raise ValueError(f"write_rollouts: {where}: variants {list(vs)} differ from episode 0's {variant_order}")
        k = int(ep.get("n_action_steps", 1))
        kinds = _array(ep.get("kinds", np.zeros(0)), np.uint8, 1, "kinds", where)
        if np.any(kinds > 3):
            raise ValueError(f"write_rollouts: {where}: kinds must be 0..3")
        N = kinds.shape[0]
        e = {
            "task": task, "task_id": tid, "success": bool(ep["success"]), "T": T, "k": k,
            "instruction": str(ep.get("instruction", task)), "seed": int(ep.get("seed", i)),
            "length": int(ep.get("length", T * k)), "variants": vs, "kinds": kinds,
            "saliency": _array(ep.get("saliency", np.zeros((T, N))), np.float32, 2, "saliency", where, T),
            "prefix_embedding": _array(ep.get("prefix_embedding", np.zeros((T, 0))), np.float32, 2, "prefix_embedding", where, T),
            "pre_velocity": _array(ep.get("pre_velocity", np.zeros((T, 0, 0))), np.float32, 3, "pre_velocity", where, T),
            "executed_chunk": _array(ep.get("executed_chunk", np.zeros((T, 0, 4))), np.float32, 3, "executed_chunk", where, T),
            "tcp": _array(ep.get("tcp", np.zeros((T, 3))), np.float32, 2, "tcp", where, T),
            "timing_ms": _array(ep.get("timing_ms", np.zeros((T, 5))), np.float64, 2, "timing_ms", where, T),
        }
        if "monitor_q" in ep:
            e["monitor_q"] = _array(ep["monitor_q"], np.float64, 1, "monitor_q", where, T)
            tau = np.asarray(ep.get("monitor_tau", np.full(T, np.nan)), dtype=np.float64)
            if tau.shape != (T,):
                raise ValueError(f"write_rollouts: {where}: monitor_tau must be (T,)")
            e["monitor_tau"] = tau  # NaN while calibrating
            e["monitor_alarm"] = _array(ep.get("monitor_alarm", np.zeros(T)), np.uint8, 1, "monitor_alarm", where, T)
        H = e["executed_chunk"].shape[1]
        e["sampled_chunks"] = _array(ep.get("action_samples", np.zeros((T, 0, H, 4))), np.float32, 4, "action_samples", where, T)
        B = e["sampled_chunks"].shape[1]
        e["sampled_ee"] = _array(ep.get("ee_samples", np.zeros((T, B, H, 3))), np.float32, 4, "ee_samples", where, T)
        if e["saliency"].shape[1] != N:
            raise ValueError(f"write_rollouts: {where}: saliency must be (T, N) with N = len(kinds) = {N}")
        if e["sampled_chunks"].shape[2] != H or e["sampled_ee"].shape[1:3] != (B, H):
            raise ValueError(f"write_rollouts: {where}: action_samples (T, B, H, 4) and ee_samples (T, B, H, 3) "
                             f"must agree with executed_chunk (T, H, 4)")
        prepared.append(e)

    tasks = [names_by_id[t] for t in sorted(names_by_id)]
    with h5py.File(path, "w") as f:
        f.attrs["format"] = ROLLOUT_FORMAT
        f.attrs["version"] = np.int64(ROLLOUT_FORMAT_VERSION)
        f.attrs["suite"] = suite
        f.attrs["seed"] = np.int64(seed)
        f.attrs["n_tasks"] = np.int64(len(tasks))
        f.attrs["tasks"] = ",".join(tasks)
        f.attrs["variants"] = ",".join(variant_order)
        f.attrs["n_samples"] = np.int64(prepared[0]["sampled_chunks"].shape[1])
        if probe is not None:
            f.attrs["calib_start"] = np.int64(probe.calib_start)
            f.attrs["calib_end"] = np.int64(probe.calib_end)
        if fingerprint is None and probe is not None:
            fingerprint = run_fingerprint(probe, variant_order, suite, default_variant)
        if fingerprint is not None:
            f.attrs["fingerprint"] = json.dumps(fingerprint, sort_keys=True)
        data = f.create_group("data")
        for i, e in enumerate(prepared):
            g = data.create_group(f"ep_{i:05d}")
            for key, value in (("global_index", i), ("task_id", e["task_id"]), ("seed", e["seed"]),
                               ("success", int(e["success"])), ("length", e["length"]), ("n_chunks", e["T"]),
                               ("n_action_steps", e["k"]), ("image_size", 0), ("sim_nonfinite_actions", 0),
                               ("sim_physics_warnings", 0)):
                g.attrs[key] = np.int64(value)
            g.attrs["task_name"] = e["task"]
            g.attrs["instruction"] = e["instruction"]
            gg = g.create_group("guard")
            gg.attrs["variants"] = ",".join(variant_order)
            gg.create_dataset("kinds", data=e["kinds"])
            gg.create_dataset("saliency", data=e["saliency"])
            for name in variant_order:
                v = e["variants"][name]
                vg = gg.create_group(name)
                vg.attrs["warnings"] = "none"
                vg.create_dataset("features", data=v["features"]).attrs["columns"] = FEATURE_COLUMNS
                vg.create_dataset("norms", data=v["norms"]).attrs["columns"] = NORM_COLUMNS
                for key in ("selected_visual", "selected_language", "ok"):
                    vg.create_dataset(key, data=v[key])
            b = g.create_group("baselines")
            for key in ("prefix_embedding", "pre_velocity", "sampled_chunks", "sampled_ee", "executed_chunk", "tcp"):
                b.create_dataset(key, data=e[key])
            g.create_dataset("timing_ms", data=e["timing_ms"]).attrs["columns"] = TIMING_COLUMNS
            if "monitor_q" in e:
                m = g.create_group("monitor")
                m.create_dataset("q", data=e["monitor_q"])
                m.create_dataset("tau", data=e["monitor_tau"])
                m.create_dataset("alarm", data=e["monitor_alarm"])
                m.attrs["stopped_on_alarm"] = np.int64(0)
            g.attrs["complete"] = np.int64(1)  # last: readers list complete episodes only
    return len(prepared)
