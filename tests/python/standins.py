"""Small stand-ins for LeRobot's SmolVLA and Pi0 policy objects (LeRobot cannot be installed
here). They reproduce the structure guard.lerobot relies on, written from the facts in
docs/python.md and shared/notes/smolvla_pi0.md, not from LeRobot's code:

- policy.model.embed_prefix(images, img_masks, lang_tokens, lang_masks[, state]) ->
  (embs, pad_masks, att_masks), prefix [cam 0 | cam 1 | language | state (SmolVLA only)];
- the VLM forward fills the prefix cache, either a DynamicCache stand-in (.layers[i].keys /
  .values, (B, kv_heads, L, head_dim), LeRobot >= 0.6.1) or a dict per layer of key_states /
  value_states, (B, L, kv_heads, head_dim) (earlier LeRobot);
- denoise_step(prefix_pad_masks, past_key_values, x_t, timestep) (SmolVLA) or
  denoise_step(state, prefix_pad_masks, past_key_values, x_t, timestep) (Pi0), whose eager
  attention normalises masked scores over [prefix ; suffix] with nn.functional.softmax;
  SmolVLA alternates self-attention (prefix + causal suffix) and cross-attention (prefix
  only) layers, Pi0 attends jointly to [prefix ; state token, actions];
- sample_actions(...) under @torch.no_grad: x = noise, t = 1, dt = -1/K, x += dt v while
  t >= -dt / 2; select_action(batch) under @torch.no_grad with an action queue; reset().
"""

import collections
import math
import types

import torch
from torch import nn

BIG_NEG = -2.3819763e38


class DynamicLayer:
    """transformers' per-layer cache entry: keys / values (B, kv_heads, L, head_dim)."""

    def __init__(self):
        self.keys = None
        self.values = None

    def update(self, keys, values):
        if self.keys is None:
            self.keys, self.values = keys, values
        else:
            self.keys = torch.cat([self.keys, keys], dim=-2)
            self.values = torch.cat([self.values, values], dim=-2)
        return self.keys, self.values


class DynamicCache:
    """transformers' DynamicCache as LeRobot >= 0.6.1 uses it: .layers[i].keys / .values."""

    def __init__(self):
        self.layers = []

    def update(self, key_states, value_states, layer_idx):
        while len(self.layers) <= layer_idx:
            self.layers.append(DynamicLayer())
        return self.layers[layer_idx].update(key_states, value_states)

    def get_seq_length(self, layer_idx=0):
        return 0 if len(self.layers) <= layer_idx else self.layers[layer_idx].keys.shape[-2]


def sinusoidal(t, width, min_period=4e-3, max_period=4.0):
    frac = torch.linspace(0.0, 1.0, width // 2, dtype=torch.float64)
    period = min_period * (max_period / min_period) ** frac
    arg = 2 * math.pi * t.to(torch.float64)[:, None] / period[None, :]
    return torch.cat([torch.sin(arg), torch.cos(arg)], dim=-1).to(torch.float32)


class FlowModel(nn.Module):
    """The flow-matching model (LeRobot's VLAFlowMatching / PI0FlowMatching stand-in)."""

    def __init__(self, kind="smolvla", cache="dynamic", seed=0, n_cams=2, per_cam=3, n_lang=5, width=8,
                 n_layers=2, kv_heads=2, heads=4, head_dim=4, chunk=5, action_dim=6, state_dim=6, num_steps=10,
                 cache_dtype=torch.float32):
        super().__init__()
        assert kind in ("smolvla", "pi0") and cache in ("dynamic", "dict")
        torch.manual_seed(seed)
        self.kind, self.cache_form, self.cache_dtype = kind, cache, cache_dtype  # bf16: a cache stored as LeRobot's bf16 runs keep it
        self.n_cams, self.per_cam, self.n_lang, self.E = n_cams, per_cam, n_lang, width
        self.L, self.Hkv, self.Hq, self.D = n_layers, kv_heads, heads, head_dim
        self.chunk, self.A, self.num_steps = chunk, action_dim, num_steps
        self.img_proj = nn.Linear(16, width)           # image (B, 3, 4, 4) -> per_cam = 3 tokens of 16
        self.embed_tokens = nn.Embedding(12, width)
        self.state_proj = nn.Linear(state_dim, width)
        self.vlm_h = nn.ModuleList(nn.Linear(width, width) for _ in range(n_layers))
        self.vlm_k = nn.ModuleList(nn.Linear(width, kv_heads * head_dim, bias=False) for _ in range(n_layers))
        self.vlm_v = nn.ModuleList(nn.Linear(width, kv_heads * head_dim, bias=False) for _ in range(n_layers))
        self.action_in_proj = nn.Linear(action_dim, width)
        self.time_mlp = nn.Linear(2 * width, width)
        self.exp_q = nn.ModuleList(nn.Linear(width, heads * head_dim, bias=False) for _ in range(n_layers))
        self.exp_k = nn.ModuleList(nn.Linear(width, kv_heads * head_dim, bias=False) for _ in range(n_layers))
        self.exp_v = nn.ModuleList(nn.Linear(width, kv_heads * head_dim, bias=False) for _ in range(n_layers))
        self.exp_o = nn.ModuleList(nn.Linear(heads * head_dim, width, bias=False) for _ in range(n_layers))
        self.action_out_proj = nn.Linear(width, action_dim)
        self.last_past_key_values = None
        self.prefix_snapshot = None

    # prefix --------------------------------------------------------------------------------
    def embed_prefix(self, images, img_masks, lang_tokens, lang_masks, state=None):
        B = lang_tokens.shape[0]
        embs, pads = [], []
        for img, m in zip(images, img_masks):
            tok = self.img_proj(img.reshape(B, 3, 16))  # (B, per_cam, E)
            embs.append(tok)
            pads.append(m[:, None].expand(B, tok.shape[1]))
        embs.append(self.embed_tokens(lang_tokens) * math.sqrt(self.E))
        pads.append(lang_masks)
        if state is not None:  # SmolVLA: one state token ends the prefix
            embs.append(self.state_proj(state)[:, None])
            pads.append(torch.ones(B, 1, dtype=torch.bool))
        embs, pads = torch.cat(embs, dim=1), torch.cat(pads, dim=1)
        att_masks = torch.zeros_like(pads)
        return embs, pads, att_masks

    def vlm_forward(self, embs):
        B, N, _ = embs.shape
        cache = DynamicCache() if self.cache_form == "dynamic" else {}
        h = embs
        for l in range(self.L):
            h = h + torch.tanh(self.vlm_h[l](h))
            k = self.vlm_k[l](h).view(B, N, self.Hkv, self.D).to(self.cache_dtype)   # (B, L, kv_heads, D)
            v = self.vlm_v[l](h).view(B, N, self.Hkv, self.D).to(self.cache_dtype)
            if self.cache_form == "dynamic":
                cache.update(k.transpose(1, 2), v.transpose(1, 2), l)
            else:
                cache[l] = {"key_states": k, "value_states": v}
        return cache

    def prefix_kv(self, past_key_values, l):
        """Layer l's cached keys and values as (B, L, kv_heads, D), read the way each form stores them."""
        if self.cache_form == "dynamic":
            k, v = past_key_values.layers[l].keys.transpose(1, 2), past_key_values.layers[l].values.transpose(1, 2)
        else:
            k, v = past_key_values[l]["key_states"], past_key_values[l]["value_states"]
        if k.dtype != self.cache_dtype:
            raise TypeError(f"stand-in: the cache holds {k.dtype}, the model stores {self.cache_dtype}")
        return k.float(), v.float()  # the expert computes in float32

    # expert ---------------------------------------------------------------------------------
    def eager_attention(self, mask, q, k, v):
        """q (B, Lq, Hq, D), k/v (B, Lk, Hkv, D), mask (B, Lq, Lk) -> (B, Lq, Hq*D), and probs."""
        B, Lq = q.shape[0], q.shape[1]
        g = self.Hq // self.Hkv
        k = k.repeat_interleave(g, dim=2)
        v = v.repeat_interleave(g, dim=2)
        att = torch.matmul(q.transpose(1, 2), k.transpose(1, 2).transpose(2, 3)) * self.D ** -0.5
        masked = torch.where(mask[:, None, :, :], att, torch.tensor(BIG_NEG))
        probs = nn.functional.softmax(masked, dim=-1)                    # (B, Hq, Lq, Lk)
        out = torch.matmul(probs, v.transpose(1, 2)).transpose(1, 2).reshape(B, Lq, -1)
        return out, probs

    def expert(self, prefix_kv, prefix_pad_masks, x_t, timestep, state=None):
        """The velocity (B, H, A) from per-layer prefix keys/values (B, L, kv_heads, D), and the
        final layer's attention probabilities (B, heads, Q, L + suffix)."""
        B, H = x_t.shape[0], x_t.shape[1]
        N = prefix_pad_masks.shape[1]
        temb = sinusoidal(timestep, self.E)
        suffix = self.action_in_proj(x_t) + self.time_mlp(torch.cat([torch.zeros(B, H, self.E), temb[:, None].expand(B, H, self.E)], -1))
        if self.kind == "pi0":
            suffix = torch.cat([self.state_proj(state)[:, None], suffix], dim=1)   # [state, a_0..a_H-1]
        S = suffix.shape[1]
        pad = prefix_pad_masks[:, None, :].expand(B, S, N)
        probs = None
        for l in range(self.L):
            K, V = prefix_kv[l]
            q = self.exp_q[l](suffix).view(B, S, self.Hq, self.D)
            cross = self.kind == "smolvla" and l % 2 == 1
            if cross:  # SmolVLA's odd layers: the prefix only
                keys, values, mask = K, V, pad
            else:      # self-attention over [prefix ; suffix]
                ks = self.exp_k[l](suffix).view(B, S, self.Hkv, self.D)
                vs = self.exp_v[l](suffix).view(B, S, self.Hkv, self.D)
                keys, values = torch.cat([K, ks], dim=1), torch.cat([V, vs], dim=1)
                inner = (torch.tril(torch.ones(S, S, dtype=torch.bool)) if self.kind == "smolvla"
                         else torch.ones(S, S, dtype=torch.bool))
                mask = torch.cat([pad, inner[None].expand(B, S, S)], dim=-1)
            out, probs = self.eager_attention(mask, q, keys, values)
            suffix = suffix + self.exp_o[l](out)
        if self.kind == "pi0":
            suffix = suffix[:, 1:]
        return self.action_out_proj(suffix), probs

    def _denoise(self, state, prefix_pad_masks, past_key_values, x_t, timestep):
        kv = [self.prefix_kv(past_key_values, l) for l in range(self.L)]
        return self.expert(kv, prefix_pad_masks, x_t, timestep, state)[0]

    # sampling --------------------------------------------------------------------------------
    @torch.no_grad()
    def sample_actions(self, images, img_masks, lang_tokens, lang_masks, state, noise=None):
        B = lang_tokens.shape[0]
        if noise is None:
            noise = torch.randn(B, self.chunk, self.A)
        if self.kind == "smolvla":
            embs, pad_masks, _ = self.embed_prefix(images, img_masks, lang_tokens, lang_masks, state=state)
        else:
            embs, pad_masks, _ = self.embed_prefix(images, img_masks, lang_tokens, lang_masks)
        past_key_values = self.vlm_forward(embs)
        self.last_past_key_values = past_key_values
        self.prefix_snapshot = [(k.clone(), v.clone()) for k, v in
                                (self.prefix_kv(past_key_values, l) for l in range(self.L))]
        dt = -1.0 / self.num_steps
        x_t = noise
        time = torch.tensor(1.0, dtype=torch.float32)
        while time >= -dt / 2:
            expanded_time = time.expand(B)
            if self.kind == "smolvla":
                v_t = self.denoise_step(pad_masks, past_key_values, x_t, expanded_time)
            else:
                v_t = self.denoise_step(state, pad_masks, past_key_values, x_t, expanded_time)
            x_t = x_t + dt * v_t
            time = time + dt
        return x_t


class SmolVLAFlow(FlowModel):
    def denoise_step(self, prefix_pad_masks, past_key_values, x_t, timestep):
        return self._denoise(None, prefix_pad_masks, past_key_values, x_t, timestep)


class Pi0Flow(FlowModel):
    def denoise_step(self, state, prefix_pad_masks, past_key_values, x_t, timestep):
        return self._denoise(state, prefix_pad_masks, past_key_values, x_t, timestep)


class Policy(nn.Module):
    """SmolVLAPolicy / PI0Policy stand-in: config, model, reset(), select_action() with a queue."""

    def __init__(self, kind="smolvla", cache="dynamic", seed=0, executed=4, n_action_steps=2, **kw):
        super().__init__()
        cls = SmolVLAFlow if kind == "smolvla" else Pi0Flow
        self.model = cls(kind=kind, cache=cache, seed=seed, **kw)
        self.config = types.SimpleNamespace(type=kind, chunk_size=self.model.chunk, n_action_steps=n_action_steps,
                                            output_features={"action": types.SimpleNamespace(shape=(executed,))})
        self.executed = executed
        self._queue = collections.deque()

    def reset(self):
        self._queue.clear()

    @torch.no_grad()
    def predict_action_chunk(self, batch):
        chunk = self.model.sample_actions(batch["images"], batch["img_masks"], batch["lang_tokens"],
                                          batch["lang_masks"], batch["state"], noise=batch.get("noise"))
        return chunk[:, :, : self.executed]

    @torch.no_grad()
    def select_action(self, batch):
        if not self._queue:
            chunk = self.predict_action_chunk(batch)
            self._queue.extend(chunk[:, : self.config.n_action_steps].transpose(0, 1))
        return self._queue.popleft()


def observation(seed=0, batch=1, cams_present=(True, True), n_lang_real=3, n_lang=5, chunk=5, action_dim=6):
    """A batch in the stand-ins' format: 2 images (B, 3, 4, 4), language with right padding, state, noise."""
    g = torch.Generator().manual_seed(seed)
    tokens = torch.randint(1, 12, (batch, n_lang), generator=g)
    mask = torch.zeros(batch, n_lang, dtype=torch.bool)
    mask[:, :n_lang_real] = True
    tokens[~mask] = 0
    return {
        "images": [torch.rand(batch, 3, 4, 4, generator=g) for _ in cams_present],
        "img_masks": [torch.full((batch,), bool(p)) for p in cams_present],
        "lang_tokens": tokens,
        "lang_masks": mask,
        "state": torch.randn(batch, 6, generator=g),
        "noise": torch.randn(batch, chunk, action_dim, generator=g),
    }
