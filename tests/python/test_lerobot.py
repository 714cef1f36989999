"""guard.lerobot.attach on stand-ins of LeRobot's SmolVLA and Pi0 policies (tests/python/standins.py;
LeRobot itself is not installable here), with both cache forms (DynamicCache and the dict per layer)."""

import pytest
import torch

import guard
import guard.lerobot
import standins

FORMS = [("smolvla", "dynamic"), ("smolvla", "dict"), ("pi0", "dynamic"), ("pi0", "dict")]


def expected_kinds(model, obs):
    """The prefix layout written out by hand: [cam 0 | cam 1 | language | state (SmolVLA)]."""
    K = guard.TokenKind
    kinds = []
    for present in obs["img_masks"]:
        kinds += [K.visual if bool(present[0]) else K.padding] * model.per_cam
    kinds += [K.language if bool(m) else K.padding for m in obs["lang_masks"][0]]
    if model.kind == "smolvla":
        kinds.append(K.other)
    return kinds


def direct_step(policy, bundle, seed, obs):
    """GUARD without the hook: the cache and the velocity built by hand from the stand-in's own
    tensors (B, L, kv_heads, D), attention returned explicitly; the same monitor settings."""
    model = policy.model
    state = obs["state"] if model.kind == "smolvla" else None
    with torch.no_grad():
        embs, pad, _ = model.embed_prefix(obs["images"], obs["img_masks"], obs["lang_tokens"], obs["lang_masks"], state)
        pkv = model.vlm_forward(embs)
    kv = [model.prefix_kv(pkv, l) for l in range(model.L)]
    cache = guard.KVCache([k.transpose(1, 2).contiguous() for k, _ in kv],
                          [v.transpose(1, 2).contiguous() for _, v in kv], expected_kinds(model, obs))

    # the stand-in's loop accumulates t += dt in float32 (as LeRobot's does): the hook passes those
    # values to denoise_step where GUARD's exact 1 - k/K is meant; do the same here
    grid, tau = [], torch.tensor(1.0, dtype=torch.float32)
    for _ in range(model.num_steps):
        grid.append(tau.clone())
        tau = tau + (-1.0 / model.num_steps)

    def velocity(x, t, c):
        n = x.shape[0]
        for g in grid:
            if abs(float(g) - float(t[0])) < 1e-4:
                t = g.expand(n)
        layers = [(k.transpose(1, 2), v.transpose(1, 2)) for k, v in zip(c.keys, c.values)]
        st = obs["state"].expand(n, -1) if model.kind == "pi0" else None
        v, probs = model.expert(layers, pad.expand(n, -1), x, t, st)
        p = probs[..., : c.n_positions]
        return v, p / p.sum(dim=-1, keepdim=True)

    head = guard.PythonHead(velocity, model.chunk, model.A, policy.executed)
    return head, cache


def run_episode(policy, n_chunks, seed0=0):
    """select_action until n_chunks chunks were generated; the observations of each chunk."""
    obs_used, actions = [], []
    for c in range(n_chunks):
        obs = standins.observation(seed0 + c)
        obs_used.append(obs)
        for _ in range(policy.config.n_action_steps):
            actions.append(policy.select_action(obs))
    return obs_used, torch.stack(actions)


@pytest.mark.parametrize("kind,cache", FORMS)
def test_hook_stream_equals_guard_run_by_hand(kind, cache, detector_dir):
    bundle = guard.DetectorBundle.load(detector_dir)
    policy = standins.Policy(kind, cache, seed=1)
    plain = standins.Policy(kind, cache, seed=1)  # the same weights, no hook
    hook = guard.lerobot.attach(policy, bundle=bundle, episode_seed=5)
    policy.reset()
    obs_list, actions = run_episode(policy, 3)
    _, plain_actions = run_episode(plain, 3)
    assert torch.equal(actions, plain_actions)  # the policy's actions are its own
    assert len(hook.history) == 3

    mon = guard.Monitor(bundle)
    mon.reset(5)
    for c, obs in enumerate(obs_list):
        head, cache_ref = direct_step(policy, bundle, 5, obs)
        with torch.enable_grad():
            ref = mon.step(head, cache_ref, obs["noise"])
        assert head.uniform_attention_calls == 0
        assert hook.history[c] == pytest.approx(list(ref.features), abs=1e-6, rel=1e-6)
    assert hook.score == pytest.approx(ref.score, abs=1e-6)
    assert hook.alarm == ref.alarm and hook.alarmed == ref.alarmed
    assert hook.last_cache.kinds == expected_kinds(policy.model, obs_list[-1])
    # GUARD's own sampling of the chunk (its saliency pass) is the policy's chunk
    assert hook.chunk_max_diff < 1e-6
    assert hook.step.ok and all(f == f for f in hook.features)


@pytest.mark.parametrize("kind", ["smolvla", "pi0"])
def test_both_cache_forms_give_one_stream(kind, detector_dir):
    bundle = guard.DetectorBundle.load(detector_dir)
    histories = []
    for form in ("dynamic", "dict"):
        policy = standins.Policy(kind, form, seed=2)
        hook = guard.lerobot.attach(policy, bundle=bundle, episode_seed=3)
        run_episode(policy, 3, seed0=10)
        histories.append(hook.history)
    assert torch.allclose(torch.tensor(histories[0]), torch.tensor(histories[1]), atol=1e-6, rtol=0)


def test_the_policy_is_left_as_it_was(detector_dir):
    policy = standins.Policy("smolvla", "dict", seed=4)
    hook = guard.lerobot.attach(policy, detector_dir)
    obs = standins.observation(7)
    policy.select_action(obs)
    model = policy.model
    # its cache was not edited (the hook works on a copy), no parameter gradient was accumulated,
    # and grad mode is back off inside select_action's no_grad
    for l, (k0, v0) in enumerate(model.prefix_snapshot):
        k, v = model.prefix_kv(model.last_past_key_values, l)
        assert torch.equal(k, k0) and torch.equal(v, v0)
        assert not k.requires_grad
    assert all(p.grad is None for p in model.parameters())
    assert torch.is_grad_enabled()
    hook.detach()
    assert "denoise_step" not in model.__dict__ and "reset" not in policy.__dict__
    assert model.denoise_step.__func__ is standins.SmolVLAFlow.denoise_step


def test_missing_camera_and_language_padding_are_never_ablated(detector_dir):
    policy = standins.Policy("smolvla", "dynamic", seed=5)
    hook = guard.lerobot.attach(policy, detector_dir)
    obs = standins.observation(3, cams_present=(True, False), n_lang_real=2)
    policy.select_action(obs)
    K = guard.TokenKind
    kinds = hook.last_cache.kinds
    assert kinds == expected_kinds(policy.model, obs)
    assert kinds[3:6] == [K.padding] * 3 and kinds[8:11] == [K.padding] * 3 and kinds[-1] == K.other


def test_reset_starts_the_episode_again(detector_dir):
    policy = standins.Policy("pi0", "dynamic", seed=6)
    hook = guard.lerobot.attach(policy, detector_dir, episode_seed=9)
    policy.reset()
    run_episode(policy, 2)
    first = list(hook.history)
    assert hook.episode_seed == 9
    policy.reset()                      # the next episode: next seed, empty history
    assert hook.history == [] and hook.episode_seed == 10
    hook.reset(9)                       # the same seed and observations: the same stream
    run_episode(policy, 2)
    assert torch.equal(torch.tensor(hook.history), torch.tensor(first))


def test_errors_name_the_problem(detector_dir):
    with pytest.raises(TypeError, match="embed_prefix, denoise_step"):
        guard.lerobot.attach(object(), detector_dir)
    with pytest.raises(FileNotFoundError):
        guard.lerobot.attach(standins.Policy(), "/nonexistent/detector")
    policy = standins.Policy("smolvla", "dynamic")
    guard.lerobot.attach(policy, detector_dir)
    with pytest.raises(ValueError, match="one observation at a time"):
        policy.select_action(standins.observation(0, batch=2))
    with pytest.raises(TypeError, match="neither a DynamicCache"):
        guard.lerobot.cache_format([1, 2])


def test_a_bf16_cache_is_monitored_in_float32_and_handed_back_in_bf16(detector_dir):
    # the stand-in refuses a cache of another dtype than its own: the hook must give it bf16 back
    bundle = guard.DetectorBundle.load(detector_dir)
    policy = standins.Policy("smolvla", "dynamic", seed=3, cache_dtype=torch.bfloat16)
    hook = guard.lerobot.attach(policy, bundle=bundle, episode_seed=1)
    obs = standins.observation(4)
    for _ in range(policy.config.n_action_steps):
        policy.select_action(obs)
    assert hook.last_cache.keys[0].dtype == torch.float32
    assert all(k == k for k in hook.features) and hook.step.ok
    assert hook.chunk_max_diff < 1e-6  # GUARD's chunk went through the same bf16 cache values
    # the float32 copy holds the bf16 values exactly
    k_policy = policy.model.last_past_key_values.layers[0].keys
    assert torch.equal(hook.last_cache.keys[0], k_policy.float())


class _LegacyDynamicCache:
    """transformers' DynamicCache before the .layers API: key_cache / value_cache lists."""

    def __init__(self, keys, values):
        self.key_cache, self.value_cache = list(keys), list(values)


def test_cache_conversions_round_trip():
    g = torch.Generator().manual_seed(0)
    keys = [torch.randn(1, 2, 7, 4, generator=g) for _ in range(3)]
    values = [torch.randn(1, 2, 7, 4, generator=g) for _ in range(3)]
    dyn = standins.DynamicCache()
    for l, (k, v) in enumerate(zip(keys, values)):
        dyn.update(k, v, l)
    legacy = {l: {"key_states": k.transpose(1, 2), "value_states": v.transpose(1, 2)} for l, (k, v) in enumerate(zip(keys, values))}
    old_dyn = _LegacyDynamicCache(keys, values)
    for pkv, form in ((dyn, "dynamic"), (legacy, "dict"), (old_dyn, "dynamic_legacy")):
        fmt, ks, vs = guard.lerobot.cache_tensors(pkv)
        assert fmt == form
        assert all(torch.equal(a, b) for a, b in zip(ks + vs, keys + values))
        doubled = guard.lerobot.rebuild_cache(pkv, [2 * k for k in keys], [2 * v for v in values])
        _, ks2, vs2 = guard.lerobot.cache_tensors(doubled)
        assert all(torch.equal(a, 2 * b) for a, b in zip(ks2 + vs2, keys + values))
        _, ks3, _ = guard.lerobot.cache_tensors(pkv)          # the template is untouched
        assert all(torch.equal(a, b) for a, b in zip(ks3, keys))
