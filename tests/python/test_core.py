"""The KV cache, the heads and the probe from Python: zero-copy tensors, a Python head with the
analytic head's weights against the C++ head (saliency and S/B/E/G to 1e-6), errors and the GIL."""

import math
import threading

import pytest
import torch

import guard

CFG = dict(chunk_size=4, action_dim=3, n_heads=2, head_dim=5)
N_VIS, N_LANG, N_OTHER, N_PAD = 6, 4, 1, 2
N = N_VIS + N_LANG + N_OTHER + N_PAD


def kinds():
    return ["visual"] * N_VIS + ["language"] * N_LANG + ["other"] * N_OTHER + ["padding"] * N_PAD


def random_cache(seed=0, layers=2, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    keys = [torch.randn(1, CFG["n_heads"], N, CFG["head_dim"], generator=g, dtype=dtype) for _ in range(layers)]
    values = [torch.randn(1, CFG["n_heads"], N, CFG["head_dim"], generator=g, dtype=dtype) for _ in range(layers)]
    return keys, values


class TorchAnalyticHead(torch.nn.Module):
    """core/analytic_head.h written again in Python: one cross-attention layer over the last
    cache layer, q = Wq x + t wt, softmax over the non-padding positions, v = Wo o + Wx x."""

    def __init__(self, wq, wt, wo, wx):
        super().__init__()
        for name, w in (("wq", wq), ("wt", wt), ("wo", wo), ("wx", wx)):
            self.register_buffer(name, w.clone())

    def velocity(self, x_t, t, cache):
        K, V = cache.keys[-1], cache.values[-1]                         # (B, Hh, N, D)
        B, H = x_t.shape[0], x_t.shape[1]
        q = torch.einsum("hda,bja->bhjd", self.wq, x_t) + t.view(B, 1, 1, 1) * self.wt.view(1, -1, 1, self.wt.shape[1])
        logits = q @ K.transpose(2, 3) / math.sqrt(K.shape[-1])          # (B, Hh, H, N)
        pad = torch.tensor([k == guard.TokenKind.padding for k in cache.kinds])
        probs = torch.softmax(logits.masked_fill(pad.view(1, 1, 1, -1), float("-inf")), dim=-1)
        o = (probs @ V).permute(0, 2, 1, 3).reshape(B, H, -1)            # (B, H, Hh*D)
        return o @ self.wo.t() + x_t @ self.wx.t(), probs                # velocity, final-layer attention


def heads(executed=0, seed=3):
    c = guard.AnalyticHead(guard.AnalyticHeadConfig(**CFG, executed_action_dim=executed), seed)
    py = TorchAnalyticHead(c.wq, c.wt, c.wo, c.wx)
    return c, guard.PythonHead(py.velocity, CFG["chunk_size"], CFG["action_dim"], executed), py


def test_cache_shares_the_callers_tensors():
    keys, values = random_cache()
    cache = guard.KVCache(keys, values, kinds())
    assert cache.n_layers == 2 and cache.batch == 1 and cache.n_positions == N and cache.head_dim == 5
    for a, b in zip(cache.keys + cache.values, keys + values):
        assert a.data_ptr() == b.data_ptr()  # no copy either way
    keys[0][0, 0, 0, 0] = 42.0
    assert float(cache.keys[0][0, 0, 0, 0]) == 42.0
    assert cache.positions(guard.TokenKind.language) == list(range(N_VIS, N_VIS + N_LANG))
    # labels as ints, enums or a tensor give the same cache
    as_int = guard.KVCache(keys, values, torch.tensor([0] * N_VIS + [1] * N_LANG + [2] * N_OTHER + [3] * N_PAD))
    assert as_int.kinds == cache.kinds


def test_cache_construction_errors_name_the_problem():
    keys, values = random_cache()
    with pytest.raises(ValueError, match="kind \"vision\""):
        guard.KVCache(keys, values, ["vision"] * N)
    with pytest.raises(ValueError):
        guard.KVCache(keys, values[:1], kinds())  # layer counts differ
    with pytest.raises(ValueError):
        guard.KVCache(keys, values, kinds()[:-1])  # N labels for N + 1 positions
    # NaN is not a construction error: the probe counts it (ok = False)
    bad = [k.clone() for k in keys]
    bad[1][0, 0, 0, 0] = float("nan")
    cache = guard.KVCache(bad, values, kinds())
    assert not cache.all_finite()


def test_python_velocity_equals_the_cpp_head():
    c, p, _ = heads()
    keys, values = random_cache(1)
    cache = guard.KVCache(keys, values, kinds())
    x = torch.randn(1, 4, 3, generator=torch.Generator().manual_seed(5))
    t = torch.tensor([0.3])
    assert torch.allclose(c.velocity(x, t, cache), p.velocity(x, t, cache), atol=1e-6, rtol=0)


def test_without_attention_the_entropy_is_that_of_a_uniform_attention():
    # a callable returning only v: E = log(number of attendable positions), a closed form
    c, _, py = heads()
    only_v = guard.PythonHead(lambda x, t, cache: py.velocity(x, t, cache)[0], 4, 3)
    probe = guard.GuardProbe(guard.ProbeConfig(calib_start=0, calib_end=1))
    probe.reset(1)
    keys, values = random_cache(4)
    s = probe.step(only_v, guard.KVCache(keys, values, kinds()), guard.gaussian_noise([1, 4, 3], 1))
    assert s.E == pytest.approx(math.log(N - N_PAD), abs=1e-6)
    assert only_v.uniform_attention_calls == 1


@pytest.mark.parametrize("executed", [0, 2])
@pytest.mark.parametrize("saliency_steps", [0, 1])
def test_python_head_gives_the_cpp_saliency_and_features(executed, saliency_steps):
    c_head, py_head, _ = heads(executed)
    cfg = guard.ProbeConfig(calib_start=0, calib_end=1, rho_vis=0.34, rho_lang=0.5, saliency_steps=saliency_steps)
    probes = [guard.GuardProbe(cfg), guard.GuardProbe(cfg)]
    for p in probes:
        p.reset(11)
    for step in range(4):
        keys, values = random_cache(100 + step)
        cache = guard.KVCache(keys, values, kinds())
        noise = guard.gaussian_noise([1, 4, 3], 7 + step)
        sc, pc = probes[0].step(c_head, cache, noise, return_pass=True)
        sp, pp = probes[1].step(py_head, cache, noise, return_pass=True)
        assert torch.allclose(pc["actions"], pp["actions"], atol=1e-6, rtol=0)
        assert torch.allclose(pc["saliency"], pp["saliency"], atol=1e-6, rtol=0)
        assert float(pc["saliency"].abs().sum()) > 0 and float(pp["saliency"][-N_PAD:].abs().sum()) == 0
        assert sc.selected_visual == sp.selected_visual and sc.selected_language == sp.selected_language
        for name in ("S", "B", "E", "G", "theta"):
            assert getattr(sp, name) == pytest.approx(getattr(sc, name), abs=1e-6, rel=0), name
        assert (sc.c, sc.b) == (sp.c, sp.b)
        assert sc.ok and sp.ok


def test_saliency_of_the_python_head_against_autograd_in_python():
    # an independent reference: the same K Euler steps and ||x[..., :E]|| in plain torch autograd
    _, py_head, py = heads(executed=2)
    keys, values = random_cache(9)
    cache = guard.KVCache(keys, values, kinds())
    noise = guard.gaussian_noise([1, 4, 3], 2)
    out = guard.saliency_pass(py_head, cache, noise, n_steps=10, grad_steps=10)
    leaves_k = [k.clone().requires_grad_(True) for k in keys]
    leaves_v = [v.clone().requires_grad_(True) for v in values]
    ref_cache = guard.KVCache(leaves_k, leaves_v, kinds())
    x = noise.clone()
    for k in range(10):
        t = torch.tensor([1.0 - k / 10.0])
        x = x + (-0.1) * py.velocity(x, t, ref_cache)[0]
    phi = x[..., :2].norm()
    grads = torch.autograd.grad(phi, leaves_k + leaves_v, allow_unused=True)  # the head reads the last layer only
    assert grads[0] is None and grads[2] is None
    g = torch.sqrt(sum((gr[0] ** 2).sum(dim=(0, 2)) for gr in grads if gr is not None))  # (N)
    assert torch.allclose(out["actions"], x.detach(), atol=1e-6, rtol=0)
    assert torch.allclose(out["saliency"], g, atol=1e-6, rtol=0)


def test_python_head_errors_reach_python():
    def wrong_shape(x, t, cache):
        return x[:, :2]

    def raises(x, t, cache):
        raise KeyError("inside the head")

    keys, values = random_cache()
    cache = guard.KVCache(keys, values, kinds())
    noise = guard.gaussian_noise([1, 4, 3], 0)
    probe = guard.GuardProbe(guard.ProbeConfig(calib_start=0, calib_end=1))
    probe.reset(0)
    with pytest.raises(ValueError, match="returned shape"):
        probe.step(guard.PythonHead(wrong_shape, 4, 3), cache, noise)
    with pytest.raises(KeyError, match="inside the head"):
        probe.step(guard.PythonHead(raises, 4, 3), cache, noise)
    with pytest.raises(ValueError, match="executed_action_dim"):
        guard.PythonHead(raises, 4, 3, 5)


def test_python_heads_in_two_threads():
    # the bindings drop the GIL around the C++ work and the head takes it back: two Python
    # threads probing at once finish (no deadlock) with the single-threaded numbers
    c_head, _, _ = heads()
    results, errors = {}, []

    def run(i):
        try:
            _, py_head, _ = heads()
            probe = guard.GuardProbe(guard.ProbeConfig(calib_start=0, calib_end=1))
            probe.reset(i)
            keys, values = random_cache(i)
            results[i] = probe.step(py_head, guard.KVCache(keys, values, kinds()), guard.gaussian_noise([1, 4, 3], i)).features()
        except Exception as e:  # pragma: no cover - reported below
            errors.append(e)

    threads = [threading.Thread(target=run, args=(i,)) for i in range(2)]
    for th in threads:
        th.start()
    for th in threads:
        th.join(timeout=60)
    assert not errors and all(not th.is_alive() for th in threads)
    for i in range(2):
        probe = guard.GuardProbe(guard.ProbeConfig(calib_start=0, calib_end=1))
        probe.reset(i)
        keys, values = random_cache(i)
        ref = probe.step(c_head, guard.KVCache(keys, values, kinds()), guard.gaussian_noise([1, 4, 3], i)).features()
        assert results[i] == pytest.approx(ref, abs=1e-6)


def test_probe_config_defaults_and_validation():
    cfg = guard.ProbeConfig()
    assert (cfg.rho_vis, cfg.lambda_p, cfg.calib_start, cfg.calib_end, cfg.n_flow_steps) == (0.1, 0.05, 25, 35, 10)
    assert guard.ProbeConfig(selection="least").selection == guard.SelectionMode.least
    assert guard.ProbeConfig(rho_vis=0.0).problems()
    with pytest.raises(ValueError):
        guard.GuardProbe(guard.ProbeConfig(rho_vis=2.0))
