"""GUARD on a LeRobot-style SmolVLA or Pi0 policy object, without editing the policy.

    import guard.lerobot
    hook = guard.lerobot.attach(policy, "my_detector")     # once, after loading the policy
    policy.reset()                                          # every episode (the hook resets with it)
    action = policy.select_action(batch)                    # unchanged; after each new chunk:
    hook.score, hook.alarm, hook.features                   # q_t, q_t > tau_t, [S, B, E, G, theta, c, b]

What the hook relies on (LeRobot's SmolVLA `VLAFlowMatching` and Pi0 `PI0FlowMatching`, read
for facts; LeRobot itself is not installed here, the tests run on stand-ins built to the
same structure, tests/python/standins.py):
- `policy.model` (or the object itself) has `embed_prefix`, `denoise_step` and `sample_actions`;
- `embed_prefix(images, img_masks, lang_tokens, lang_masks[, state])` returns
  (embs, pad_masks, att_masks) for the prefix [camera 0 | ... | camera C-1 | language | state];
  SmolVLA passes the state (one token at the end of the prefix), Pi0 does not (its state is in
  the suffix); every camera has the same number of tokens;
- `sample_actions` builds the prefix cache once (embed_prefix and the VLM forward), then calls
  `denoise_step(..., prefix_pad_masks, past_key_values, x_t, timestep)` K times from t = 1
  (x_t = noise) down to t = 1/K with x <- x + dt v, dt = -1/K;
- `past_key_values` is, since LeRobot 0.6.1, a transformers `DynamicCache` whose
  `.layers[i].keys / .values` are (B, kv_heads, L, head_dim) after RoPE (older transformers:
  `.key_cache[i] / .value_cache[i]`), and before, a dict {layer: {"key_states", "value_states"}}
  of (B, L, kv_heads, head_dim) tensors; the type is checked at run time.

The hook wraps those three methods on the instance (detach() restores them). While the policy
samples a chunk under its own @torch.no_grad, the hook takes a copy of the prefix cache and
the noise at the first denoise_step; when sample_actions returns, it runs GUARD's monitor step
under torch.enable_grad() on that copy, with `denoise_step` as the velocity (a guard.PythonHead,
so saliency back-propagates through the policy's own expert), and leaves the policy's actions,
cache and parameters as they were. GUARD samples the chunk again from the same noise (its
saliency pass); hook.chunk_max_diff says how far that chunk is from the policy's own.
The probe's entropy E reads the final layer's attention: LeRobot's eager attention computes it
with torch.nn.functional.softmax over [prefix ; suffix], and the hook keeps the last such call of
each velocity call (its first N columns, renormalised); with another attention implementation E
reads a uniform attention (counted in the head's uniform_attention_calls). At GUARD's Euler times
the hook passes the policy's own time values (its loop accumulates t += dt in float32), so GUARD's
chunk re-traces the policy's. One observation at a time (batch 1), as in a control loop.
"""

import copy
import inspect
import os
import threading

import torch
import torch.nn.functional as F

from . import _core
from .layout import kinds_from_ranges

_TIME_NAMES = ("timestep", "time", "t")


def _flow_model(policy):
    for obj in (policy, getattr(policy, "model", None)):
        if obj is not None and all(hasattr(obj, n) for n in ("embed_prefix", "denoise_step", "sample_actions")):
            return obj
    raise TypeError("guard.lerobot.attach: neither the policy nor policy.model has embed_prefix, denoise_step and "
                    f"sample_actions (got {type(policy).__name__}); is this a LeRobot SmolVLA or Pi0 policy?")


# --- the prefix cache, in either of LeRobot's two forms -------------------------------------

def cache_format(past_key_values):
    """'dynamic' (.layers[i].keys/.values), 'dynamic_legacy' (.key_cache/.value_cache lists) or
    'dict' ({layer: {"key_states", "value_states"}}); TypeError otherwise."""
    if hasattr(past_key_values, "layers") and all(hasattr(l, "keys") and hasattr(l, "values")
                                                   for l in past_key_values.layers):
        return "dynamic"
    if hasattr(past_key_values, "key_cache") and hasattr(past_key_values, "value_cache"):
        return "dynamic_legacy"
    if isinstance(past_key_values, (dict, list, tuple)):
        items = past_key_values.values() if isinstance(past_key_values, dict) else past_key_values
        if all(isinstance(e, dict) and "key_states" in e and "value_states" in e for e in items):
            return "dict"
    raise TypeError(f"guard.lerobot: past_key_values of type {type(past_key_values).__name__} is neither a "
                    "DynamicCache (.layers[i].keys/.values) nor a dict of key_states/value_states per layer")


def cache_tensors(past_key_values):
    """(format, keys, values): per-layer (B, kv_heads, L, head_dim) views of the cache, in layer order."""
    fmt = cache_format(past_key_values)
    if fmt == "dynamic":
        return fmt, [l.keys for l in past_key_values.layers], [l.values for l in past_key_values.layers]
    if fmt == "dynamic_legacy":
        return fmt, list(past_key_values.key_cache), list(past_key_values.value_cache)
    if isinstance(past_key_values, dict):
        order = sorted(past_key_values)
        entries = [past_key_values[i] for i in order]
    else:
        entries = list(past_key_values)
    # dict form: (B, L, kv_heads, head_dim) -> (B, kv_heads, L, head_dim)
    return fmt, [e["key_states"].transpose(1, 2) for e in entries], [e["value_states"].transpose(1, 2) for e in entries]


def rebuild_cache(template, keys, values):
    """A new cache of template's form holding keys/values ((B, kv_heads, L, head_dim) each);
    template and its layers are not modified (shallow copies with the tensors replaced)."""
    fmt = cache_format(template)
    if fmt == "dynamic":
        new = copy.copy(template)
        layers = []
        for layer, k, v in zip(template.layers, keys, values):
            nl = copy.copy(layer)
            nl.keys, nl.values = k, v
            layers.append(nl)
        new.layers = layers
        return new
    if fmt == "dynamic_legacy":
        new = copy.copy(template)
        new.key_cache, new.value_cache = list(keys), list(values)
        return new
    if isinstance(template, dict):
        return {i: {"key_states": k.transpose(1, 2), "value_states": v.transpose(1, 2)}
                for i, k, v in zip(sorted(template), keys, values)}
    return [{"key_states": k.transpose(1, 2), "value_states": v.transpose(1, 2)} for k, v in zip(keys, values)]


# --- the final layer's attention, for the probe's entropy E ---------------------------------

class _SoftmaxCapture:
    """While active (one velocity call, this thread only), keeps the last output of
    torch.nn.functional.softmax shaped (B, heads, Q, L) with L >= N: LeRobot's eager attention
    (SmolVLA's and Pi0's expert) normalises the masked scores over [prefix cache (N) ; suffix]
    with it, layer after layer, so the last one is the final layer's. attention() gives its
    first N columns renormalised over N (the cache positions), or None when nothing was seen
    (an attention implementation without that softmax: E then reads a uniform attention,
    counted in PythonHead.uniform_attention_calls)."""

    def __init__(self, n_positions, batch):
        self.n, self.batch, self.last = n_positions, batch, None

    def __enter__(self):
        self.orig = F.softmax
        self.thread = threading.get_ident()
        cap = self

        def softmax(input, *args, **kwargs):
            out = cap.orig(input, *args, **kwargs)
            if (threading.get_ident() == cap.thread and out.dim() == 4 and out.shape[0] == cap.batch
                    and out.shape[-1] >= cap.n):
                cap.last = out
            return out

        F.softmax = softmax
        return self

    def __exit__(self, *exc):
        F.softmax = self.orig
        return False

    def attention(self):
        if self.last is None:
            return None
        p = self.last.detach()[..., : self.n].to(torch.float32)
        return p / p.sum(dim=-1, keepdim=True).clamp_min(1e-30)


# --- the hook --------------------------------------------------------------------------------

class GuardHook:
    """GUARD attached to one policy. After each chunk: score (q_t), band (tau_t), alarm,
    alarmed (some step of the episode alarmed), features ([S, B, E, G, theta, c, b]), step (the
    guard.MonitorStep), chunk_max_diff; this episode's history (features per chunk), scores,
    bands and alarms (what guard.write_rollouts records)."""

    def __init__(self, policy, bundle, episode_seed=0, executed_action_dim=None, horizon=0):
        self.policy = policy
        self.model = _flow_model(policy)
        self.bundle = bundle
        self.monitor = _core.Monitor(bundle, horizon=horizon)
        self.executed_action_dim = executed_action_dim
        self._seed = int(episode_seed)
        self.step = None
        self._orig = {n: getattr(self.model, n) for n in ("embed_prefix", "denoise_step", "sample_actions")}
        self._orig_reset = getattr(policy, "reset", None)
        self._denoise_sig = inspect.signature(self._orig["denoise_step"])
        self._embed_sig = inspect.signature(self._orig["embed_prefix"])
        self._rec = None
        self._sampling = False
        self.enabled = True
        self.last_cache = None  # the guard.KVCache of the last chunk (a copy of the policy's)
        self._install()
        self.reset()

    # episode state ------------------------------------------------------------------------
    def reset(self, episode_seed=None):
        """Starts an episode (policy.reset() calls it): the monitor's seed is episode_seed, else
        the next one (attach's episode_seed for the first episode, then +1 per episode that ran)."""
        if episode_seed is not None:
            self._seed = int(episode_seed)
        elif self.step is not None:  # the episode that ends ran: the next seed
            self._seed += 1
        self.monitor.reset(self._seed)
        self.episode_seed = self._seed
        self.step = None
        self.score = float("nan")
        self.band = float("nan")
        self.alarm = False
        self.alarmed = False
        self.features = None
        self.history = []  # features of every chunk this episode
        self.scores, self.bands, self.alarms = [], [], []
        self.chunk_max_diff = float("nan")

    def detach(self):
        """Removes the hook: the policy's methods are its own again."""
        for name in self._orig:
            self.model.__dict__.pop(name, None)
        if self._orig_reset is not None:
            self.policy.__dict__.pop("reset", None)

    # wrapping -----------------------------------------------------------------------------
    def _install(self):
        hook = self

        def embed_prefix(*args, **kwargs):
            out = hook._orig["embed_prefix"](*args, **kwargs)
            if hook._sampling:
                hook._record_layout(hook._embed_sig.bind(*args, **kwargs), out)
            return out

        def denoise_step(*args, **kwargs):
            if hook._sampling and hook._rec is not None:
                if "bound" not in hook._rec:
                    hook._record_step(hook._denoise_sig.bind(*args, **kwargs))
                t = hook._denoise_sig.bind(*args, **kwargs).arguments[hook._rec["time_name"]]
                hook._rec["times"].append(t.detach().reshape(-1)[:1].clone())
            return hook._orig["denoise_step"](*args, **kwargs)

        def sample_actions(*args, **kwargs):
            if not hook.enabled:
                return hook._orig["sample_actions"](*args, **kwargs)
            hook._rec, hook._sampling = {}, True
            try:
                actions = hook._orig["sample_actions"](*args, **kwargs)
            finally:
                hook._sampling = False
            hook._after_chunk(actions)
            return actions

        self.model.embed_prefix = embed_prefix
        self.model.denoise_step = denoise_step
        self.model.sample_actions = sample_actions
        if self._orig_reset is not None:
            def reset(*args, **kwargs):
                out = hook._orig_reset(*args, **kwargs)
                hook.reset()
                return out
            self.policy.reset = reset

    def _record_layout(self, bound, out):
        a = bound.arguments
        images, lang = a.get("images"), a.get("lang_tokens")
        if images is None or lang is None:
            raise TypeError("guard.lerobot: embed_prefix was called without images / lang_tokens")
        embs, pad_masks = out[0], out[1]
        n_cams, n_lang = len(images), int(lang.shape[1])
        n_state = 1 if a.get("state") is not None else 0  # SmolVLA: a state token ends the prefix
        n_img_total = int(embs.shape[1]) - n_lang - n_state
        if n_cams == 0 or n_img_total <= 0 or n_img_total % n_cams:
            raise ValueError(f"guard.lerobot: a prefix of {embs.shape[1]} tokens with {n_cams} cameras, {n_lang} language "
                             f"tokens and {n_state} state token does not split into equal camera blocks")
        per_cam = n_img_total // n_cams
        self._rec["layout"] = {"n_positions": int(embs.shape[1]), "n_cams": n_cams, "per_cam": per_cam,
                               "n_lang": n_lang, "n_state": n_state}
        self._rec["pad_masks"] = pad_masks.detach().clone()

    def _record_step(self, bound):
        a = dict(bound.arguments)
        if "past_key_values" not in a or "x_t" not in a:
            raise TypeError(f"guard.lerobot: denoise_step{self._denoise_sig} has no past_key_values / x_t argument")
        tname = next((n for n in _TIME_NAMES if n in a), None)
        if tname is None:
            raise TypeError(f"guard.lerobot: denoise_step{self._denoise_sig} has no timestep argument")
        pkv = a["past_key_values"]
        fmt, keys, values = cache_tensors(pkv)
        # a copy, taken before the policy's own denoising could append to its cache
        self._rec.update(
            bound=a, time_name=tname, format=fmt, template=pkv,
            keys=[k.detach().to(torch.float32).contiguous().clone() for k in keys],
            values=[v.detach().to(torch.float32).contiguous().clone() for v in values],
            cache_dtype=keys[0].dtype, x_dtype=a["x_t"].dtype, t_dtype=a[tname].dtype,
            noise=a["x_t"].detach().to(torch.float32).clone(), t0=float(a[tname].reshape(-1)[0]), times=[])

    def _kinds(self, rec, n_positions):
        lay = rec.get("layout")
        if lay is None or lay["n_positions"] != n_positions:
            raise ValueError("guard.lerobot: the cache has " + str(n_positions) + " positions but embed_prefix "
                             "described " + (str(lay["n_positions"]) if lay else "no prefix") + " this chunk")
        c, p, n_lang = lay["n_cams"], lay["per_cam"], lay["n_lang"]
        visual = [(i * p, (i + 1) * p) for i in range(c)]
        language = [(c * p, c * p + n_lang)]
        return kinds_from_ranges(n_positions, visual=visual, language=language, pad_mask=rec["pad_masks"][0])

    def _head(self, rec):
        orig = self._orig["denoise_step"]
        bound, tname = rec["bound"], rec["time_name"]
        template, cdt, xdt, tdt = rec["template"], rec["cache_dtype"], rec["x_dtype"], rec["t_dtype"]
        H, A = int(rec["noise"].shape[1]), int(rec["noise"].shape[2])

        times = rec["times"]

        def policy_time(t):
            # GUARD's Euler times are 1 - k/K exactly; the policy's loop accumulates t += dt in its
            # own precision. Where GUARD asks for one of the policy's steps, pass the policy's value,
            # so that its saliency pass re-traces the policy's own velocity calls.
            t0 = float(t.reshape(-1)[0])
            for tr in times:
                if abs(float(tr) - t0) < 1e-4 and bool((t == t.reshape(-1)[0]).all()):
                    return tr.to(t.dtype).expand(t.shape)
            return t

        def velocity(x_t, t, cache):
            n = x_t.shape[0]
            args = {}
            for name, value in bound.items():
                if torch.is_tensor(value) and value.dim() > 0 and value.shape[0] == 1 and n > 1:
                    value = value.expand(n, *value.shape[1:])  # e.g. prefix_pad_masks, Pi0's state
                args[name] = value
            args["past_key_values"] = rebuild_cache(template, [k.to(cdt) for k in cache.keys],
                                                    [v.to(cdt) for v in cache.values])
            args["x_t"] = x_t.to(xdt)
            args[tname] = policy_time(t).to(tdt)
            with _SoftmaxCapture(cache.n_positions, n) as cap:
                v = orig(**args).to(torch.float32)
            return v, cap.attention()

        executed = self.executed_action_dim or _executed_dim(self.policy, A)
        return _core.PythonHead(velocity, H, A, executed)

    def _after_chunk(self, actions):
        rec = self._rec
        self._rec = None
        if not rec or "bound" not in rec:
            raise RuntimeError("guard.lerobot: sample_actions returned without calling denoise_step")
        if rec["noise"].shape[0] != 1:
            raise ValueError(f"guard.lerobot: GUARD monitors one observation at a time; this chunk has batch "
                             f"{rec['noise'].shape[0]}")
        if abs(rec["t0"] - 1.0) > 1e-6:
            raise ValueError(f"guard.lerobot: the first denoise_step ran at t = {rec['t0']}, expected 1 (noise)")
        n_positions = int(rec["keys"][0].shape[2])
        cache = _core.KVCache(rec["keys"], rec["values"], self._kinds(rec, n_positions))
        head = self._head(rec)
        with torch.enable_grad():
            s = self.monitor.step(head, cache, rec["noise"])
        self.last_cache = cache
        self.step = s
        self.score, self.band, self.alarm, self.alarmed = s.score, s.band, s.alarm, s.alarmed
        self.features = list(s.features)
        self.history.append(self.features)
        self.scores.append(s.score)
        self.bands.append(s.band)
        self.alarms.append(int(s.alarm))
        if torch.is_tensor(actions) and actions.shape[-1] >= 1 and actions.dim() == 3:
            a = actions.detach().to(torch.float32)
            g = s.actions[..., : a.shape[-1]]
            if g.shape == a.shape:
                self.chunk_max_diff = float((g - a).abs().max())


def _executed_dim(policy, A):
    """The action feature's size from a LeRobot config (output_features["action"].shape), else A."""
    cfg = getattr(policy, "config", None)
    feats = getattr(cfg, "output_features", None) if cfg is not None else None
    if isinstance(feats, dict):
        for key, f in feats.items():
            if key == "action" or key.endswith("action"):
                shape = getattr(f, "shape", None) or (f.get("shape") if isinstance(f, dict) else None)
                if shape:
                    return min(int(shape[0]), A)
    return A


def attach(policy, detector_dir=None, *, bundle=None, episode_seed=0, executed_action_dim=None, horizon=0):
    """Monitors `policy` (a LeRobot SmolVLA / Pi0 policy, or its flow model) with the detector folder
    written by `guard fit-detector` (or a loaded guard.DetectorBundle). Returns the GuardHook."""
    if bundle is None:
        if detector_dir is None:
            raise ValueError("guard.lerobot.attach: give detector_dir or bundle")
        if not os.path.isdir(detector_dir):
            raise FileNotFoundError(f"guard.lerobot.attach: {detector_dir} is not a detector folder (guard fit-detector --out)")
        bundle = _core.DetectorBundle.load(str(detector_dir))
    return GuardHook(policy, bundle, episode_seed=episode_seed, executed_action_dim=executed_action_dim, horizon=horizon)
