"""The C++ SmolVLA (guard.SmolVLA, e.g. the shipped policy) behind LeRobot's flow-model interface:
embed_prefix / VLM forward / denoise_step / sample_actions, with the prefix cache as a transformers-
style DynamicCache (.layers[i].keys / .values) or LeRobot's older dict per layer. It lets
guard.lerobot.attach run on a real policy without LeRobot (the overhead benchmark and
tests/python/test_policy.py use it); with LeRobot installed you attach to its policy instead.

The C++ expert computes its final-layer attention inside; denoise_step re-emits it through
torch.nn.functional.softmax, where LeRobot's eager attention computes it, so the hook reads the
probe's entropy E from it as it does on LeRobot's models.
"""

import collections
import types

import torch
from torch import nn

import guard
import guard.lerobot


class _Layer:
    def __init__(self, keys, values):
        self.keys, self.values = keys, values


class _DynamicCache:
    """The part of transformers' DynamicCache the hook reads: .layers[i].keys / .values."""

    def __init__(self, keys, values):
        self.layers = [_Layer(k, v) for k, v in zip(keys, values)]


class CppSmolVLAFlow:
    def __init__(self, policy, cache_form="dynamic"):
        self.policy = policy
        self.cache_form = cache_form
        self.num_steps = policy.num_steps
        self._kinds = None
        self._cache = None

    def embed_prefix(self, images, img_masks, lang_tokens, lang_masks, state=None):
        out = self.policy.encode_tokens(list(images), lang_tokens, lang_masks, state,
                                        camera_present=[bool(m[0]) for m in img_masks])
        self._cache, self._kinds = out["cache"], out["cache"].kinds
        pad = torch.tensor([k != guard.TokenKind.padding for k in self._kinds])[None]
        return out["hidden"], pad, torch.zeros_like(pad)

    def vlm_forward(self, embs):
        c = self._cache
        if self.cache_form == "dynamic":
            return _DynamicCache(list(c.keys), list(c.values))
        return {l: {"key_states": k.transpose(1, 2), "value_states": v.transpose(1, 2)}
                for l, (k, v) in enumerate(zip(c.keys, c.values))}

    def denoise_step(self, prefix_pad_masks, past_key_values, x_t, timestep):
        _, keys, values = guard.lerobot.cache_tensors(past_key_values)
        cache = guard.KVCache(keys, values, self._kinds)
        v, probs = self.policy.expert.velocity_with_attention(x_t, timestep, cache)
        nn.functional.softmax(torch.log(probs), dim=-1)  # the final layer's attention, where LeRobot computes it
        return v

    @torch.no_grad()
    def sample_actions(self, images, img_masks, lang_tokens, lang_masks, state, noise=None):
        B = lang_tokens.shape[0]
        if noise is None:
            noise = torch.randn(B, self.policy.chunk_size, self.policy.max_action_dim)
        embs, pad_masks, _ = self.embed_prefix(images, img_masks, lang_tokens, lang_masks, state=state)
        past_key_values = self.vlm_forward(embs)
        dt = -1.0 / self.num_steps
        x_t = noise
        time = torch.tensor(1.0, dtype=torch.float32)
        while time >= -dt / 2:
            v_t = self.denoise_step(pad_masks, past_key_values, x_t, time.expand(B))
            x_t = x_t + dt * v_t
            time = time + dt
        return x_t


class CppSmolVLAPolicy:
    """A SmolVLAPolicy-like object: .model, .config, reset(), select_action(batch) with a queue."""

    def __init__(self, policy, cache_form="dynamic"):
        self.model = CppSmolVLAFlow(policy, cache_form)
        self.cpp = policy
        self.config = types.SimpleNamespace(type="smolvla", chunk_size=policy.chunk_size,
                                            n_action_steps=policy.n_action_steps,
                                            output_features={"action": types.SimpleNamespace(shape=(policy.action_dim,))})
        self._queue = collections.deque()

    def reset(self):
        self._queue.clear()

    @torch.no_grad()
    def select_action(self, batch):
        if not self._queue:
            tokens, mask = self.cpp.tokenize(batch["task"])
            chunk = self.model.sample_actions(batch["images"], batch["img_masks"], tokens, mask, batch["state"],
                                              noise=batch.get("noise"))
            actions = self.cpp.unnormalize_actions(chunk)
            self._queue.extend(actions[:, : self.config.n_action_steps].transpose(0, 1))
        return self._queue.popleft()
