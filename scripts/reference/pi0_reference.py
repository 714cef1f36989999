#!/usr/bin/python3
"""Independent reference for GUARD's C++ Pi0 (run with Debian's python3-torch).

Written from shared/notes/smolvla_pi0.md ("Pi0") and the published LeRobot/openpi
semantics, not from the C++: reads a LeRobot-layout pi0 folder (config.json +
model.safetensors parsed with struct/json/numpy) and an inputs file, and rebuilds
the model with plain tensor maths: patches cut by reshape (no conv), explicit
LayerNorm and tanh-GELU formulas, Gemma RMSNorm x/rms * (1 + w), RoPE as a
complex rotation, attention per query head with a 2-D mask built from
LeRobot's cumulative "att_masks" rule (token i sees j when cumsum[j] <= cumsum[i]
and both are valid). Writes a safetensors file with

  prefix.k.<l>, prefix.v.<l>   (B, Hkv, N, D) prefix KV cache, keys post-RoPE
  pooled                       (B, E) mean final-norm prefix hidden state over valid positions
  velocity                     (B, H, A) v(x_t, t) under that cache
  chunk                        (B, H, A) after num_steps Euler steps from `noise` (t = 1 -> 0)

Usage: pi0_reference.py CHECKPOINT_DIR INPUTS.safetensors OUT.safetensors [--bug-mask] [--bug-rope]
  --bug-mask: deliberately wrong suffix mask (action tokens causal instead of bidirectional)
  --bug-rope: deliberately wrong suffix RoPE (positions from 0 instead of after the valid prefix)
Inputs: images (B,C,3,S,S), tokens (B,L) (I64), token_mask (B,L) (0/1), state (B,max_state_dim),
        x_t (B,H,A), t (B), noise (B,H,A), camera_present (C) (0/1).
"""
import json
import math
import struct
import sys

import numpy as np
import torch

DT = {"F32": np.float32, "F16": np.float16, "F64": np.float64, "I64": np.int64, "I32": np.int32, "U8": np.uint8}


def read_safetensors(path):
    with open(path, "rb") as f:
        raw = f.read()
    n = struct.unpack("<Q", raw[:8])[0]
    header = json.loads(raw[8:8 + n].decode("utf-8"))
    meta = header.pop("__metadata__", {})
    out = {}
    for name, e in header.items():
        b, en = e["data_offsets"]
        buf = raw[8 + n + b: 8 + n + en]
        if e["dtype"] == "BF16":
            arr = (np.frombuffer(buf, dtype=np.uint16).astype(np.uint32) << 16).view(np.float32)
        else:
            arr = np.frombuffer(buf, dtype=DT[e["dtype"]])
        out[name] = torch.from_numpy(arr.copy()).reshape(e["shape"])
    return out, meta


def write_safetensors(path, tensors):
    header, blobs, off = {}, [], 0
    for name in sorted(tensors):
        a = tensors[name].detach().to(torch.float32).contiguous().numpy().tobytes()
        header[name] = {"dtype": "F32", "shape": list(tensors[name].shape), "data_offsets": [off, off + len(a)]}
        blobs.append(a)
        off += len(a)
    h = json.dumps(header).encode("utf-8")
    h += b" " * ((8 - len(h) % 8) % 8)
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(h)))
        f.write(h)
        for b in blobs:
            f.write(b)


def canonical(sd):
    out = {}
    for k, v in sd.items():
        k = k if k.startswith("model.") else "model." + k
        for old, new in (("model.time_mlp_in.", "model.action_time_mlp_in."), ("model.time_mlp_out.", "model.action_time_mlp_out.")):
            if k.startswith(old):
                k = new + k[len(old):]
        out[k] = v.double()
    emb = "model.paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight"
    if emb not in out:
        out[emb] = out["model.paligemma_with_expert.paligemma.lm_head.weight"]
    return out


def layer_norm(x, w, b, eps):
    mu = x.mean(-1, keepdim=True)
    var = ((x - mu) ** 2).mean(-1, keepdim=True)
    return (x - mu) / torch.sqrt(var + eps) * w + b


def gemma_rms(x, w, eps):
    return x / torch.sqrt((x * x).mean(-1, keepdim=True) + eps) * (1.0 + w)


def gelu_tanh(x):
    return 0.5 * x * (1.0 + torch.tanh(math.sqrt(2.0 / math.pi) * (x + 0.044715 * x ** 3)))


def lin(x, W, pfx, bias=True):
    y = x @ W[pfx + ".weight"].T
    return y + W[pfx + ".bias"] if bias else y


def rope(x, pos, base):
    # x (B, heads, S, D): pairs (x[i], x[i + D/2]) rotated by angle pos / base^(2i/D), as a complex product.
    d = x.shape[-1]
    half = d // 2
    inv = base ** (-(2.0 * torch.arange(half, dtype=torch.float64)) / d)
    ang = pos.double()[:, None] * inv[None, :]              # (S, half)
    z = torch.complex(x[..., :half], x[..., half:]) * torch.exp(1j * ang)
    return torch.cat([z.real, z.imag], dim=-1)


def attention(q, k, v, allowed):
    # q (B, Hq, S, D), k/v (B, Hkv, M, D), allowed (S, M) bool; per query head explicitly.
    hq, hkv = q.shape[1], k.shape[1]
    outs = []
    for h in range(hq):
        kv = h // (hq // hkv)
        s = q[:, h] @ k[:, kv].transpose(-1, -2) / math.sqrt(q.shape[-1])
        s = s.masked_fill(~allowed[None], float("-inf"))
        p = torch.nan_to_num(torch.softmax(s, dim=-1), nan=0.0)  # a padding row sees nothing: zero output
        outs.append(p @ v[:, kv])                               # (B, S, D)
    return torch.cat(outs, dim=-1)                              # (B, S, Hq*D) head-major


def mask_2d(att, valid):
    # LeRobot's make_att_2d_masks: i sees j iff cumsum(att)[j] <= cumsum(att)[i], both valid.
    cs = torch.cumsum(att, 0)
    return (cs[None, :] <= cs[:, None]) & valid[None, :] & valid[:, None]


def main():
    ckpt, inputs_path, out_path = sys.argv[1:4]
    bug_mask = "--bug-mask" in sys.argv[4:]
    bug_rope = "--bug-rope" in sys.argv[4:]
    cfg = json.load(open(f"{ckpt}/config.json"))
    raw, meta = read_safetensors(f"{ckpt}/model.safetensors")
    W = canonical(raw)
    I, _ = read_safetensors(inputs_path)
    PG = "model.paligemma_with_expert.paligemma.model."
    VT = PG + "vision_tower.vision_model."
    LM = PG + "language_model."
    EX = "model.paligemma_with_expert.gemma_expert.model."
    v_heads = int(meta.get("guard.vision.n_heads", 16))
    v_eps = float(meta.get("guard.vision.layer_norm_eps", 1e-6))
    hd = int(meta.get("guard.text.head_dim", 256))
    eps = float(meta.get("guard.rms_norm_eps", 1e-6))
    base = 10000.0
    H = int(cfg.get("chunk_size", 50))
    K = int(cfg.get("num_steps", cfg.get("num_inference_steps", 10)))
    min_p, max_p = float(cfg.get("min_period", 4e-3)), float(cfg.get("max_period", 4.0))

    def n_layers(pfx):
        return 1 + max(int(k[len(pfx):].split(".")[0]) for k in W if k.startswith(pfx))

    images = I["images"].double()
    B, C, _, S, _ = images.shape
    present = I["camera_present"].bool()
    tokens = I["tokens"].long()
    tmask = I["token_mask"].bool()
    state = I["state"].double()

    # ---- SigLIP per camera: patches by reshape, explicit matmul ----
    pw = W[VT + "embeddings.patch_embedding.weight"]           # (Dv, 3, p, p)
    Dv, p = pw.shape[0], pw.shape[2]
    g = S // p
    nv = n_layers(VT + "encoder.layers.")
    img_tok = []
    for c in range(C):
        x = images[:, c].reshape(B, 3, g, p, g, p).permute(0, 2, 4, 1, 3, 5).reshape(B, g * g, 3 * p * p)
        x = x @ pw.reshape(Dv, -1).T + W[VT + "embeddings.patch_embedding.bias"]
        x = x + W[VT + "embeddings.position_embedding.weight"][None]
        vd = Dv // v_heads
        for i in range(nv):
            P = VT + f"encoder.layers.{i}."
            h = layer_norm(x, W[P + "layer_norm1.weight"], W[P + "layer_norm1.bias"], v_eps)
            q = lin(h, W, P + "self_attn.q_proj").reshape(B, -1, v_heads, vd).transpose(1, 2)
            k = lin(h, W, P + "self_attn.k_proj").reshape(B, -1, v_heads, vd).transpose(1, 2)
            v = lin(h, W, P + "self_attn.v_proj").reshape(B, -1, v_heads, vd).transpose(1, 2)
            full = torch.ones(g * g, g * g, dtype=torch.bool)
            x = x + lin(attention(q, k, v, full), W, P + "self_attn.out_proj")
            h = layer_norm(x, W[P + "layer_norm2.weight"], W[P + "layer_norm2.bias"], v_eps)
            x = x + lin(gelu_tanh(lin(h, W, P + "mlp.fc1")), W, P + "mlp.fc2")
        x = layer_norm(x, W[VT + "post_layernorm.weight"], W[VT + "post_layernorm.bias"], v_eps)
        img_tok.append(lin(x, W, PG + "multi_modal_projector.linear"))   # not scaled
    E = img_tok[0].shape[-1]
    lang = W[LM + "embed_tokens.weight"][tokens] * math.sqrt(E)
    emb = torch.cat(img_tok + [lang], dim=1)                   # (B, N, E)
    T = g * g
    valid = torch.cat([present[c].repeat(T) for c in range(C)] + [tmask[0]])
    N = valid.numel()
    pos = torch.cumsum(valid.long(), 0) - 1
    allowed = mask_2d(torch.zeros(N, dtype=torch.long), valid)  # prefix: all att 0 -> bidirectional

    # ---- Gemma prefix ----
    nl = n_layers(LM + "layers.")
    cache_k, cache_v, out = [], [], {}
    h = emb
    for l in range(nl):
        P = LM + f"layers.{l}."
        x = gemma_rms(h, W[P + "input_layernorm.weight"], eps)
        q = lin(x, W, P + "self_attn.q_proj", False)
        k = lin(x, W, P + "self_attn.k_proj", False)
        v = lin(x, W, P + "self_attn.v_proj", False)
        hq, hkv = q.shape[-1] // hd, k.shape[-1] // hd
        q = rope(q.reshape(B, N, hq, hd).transpose(1, 2), pos, base)
        k = rope(k.reshape(B, N, hkv, hd).transpose(1, 2), pos, base)
        v = v.reshape(B, N, hkv, hd).transpose(1, 2)
        cache_k.append(k)
        cache_v.append(v)
        out[f"prefix.k.{l}"], out[f"prefix.v.{l}"] = k, v
        h = h + lin(attention(q, k, v, allowed), W, P + "self_attn.o_proj", False)
        x = gemma_rms(h, W[P + "post_attention_layernorm.weight"], eps)
        h = h + lin(gelu_tanh(lin(x, W, P + "mlp.gate_proj", False)) * lin(x, W, P + "mlp.up_proj", False),
                    W, P + "mlp.down_proj", False)
    hid = gemma_rms(h, W[LM + "norm.weight"], eps)
    wv = valid.double()[None, :, None]
    out["pooled"] = (hid * wv).sum(1) / wv.sum()

    # ---- expert over the suffix [state, actions] ----
    n_valid = int(valid.sum())
    att = torch.tensor([1, 1] + [0] * (H - 1)) if not bug_mask else torch.tensor([1] * (H + 1))
    full_att = torch.cat([torch.zeros(N, dtype=torch.long), att])
    full_valid = torch.cat([valid, torch.ones(H + 1, dtype=torch.bool)])
    suffix_allowed = mask_2d(full_att, full_valid)[N:]         # (H+1, N+H+1)
    spos = (torch.arange(H + 1) if bug_rope else n_valid + torch.arange(H + 1))
    ne = n_layers(EX + "layers.")

    def temb(t, width):
        frac = torch.linspace(0.0, 1.0, width // 2, dtype=torch.float64)
        period = min_p * (max_p / min_p) ** frac
        a = 2 * math.pi * t.double()[:, None] / period[None, :]
        return torch.cat([torch.sin(a), torch.cos(a)], dim=-1)

    def velocity(x_t, t):
        s = lin(state, W, "model.state_proj")[:, None]          # (B, 1, W)
        a = lin(x_t.double(), W, "model.action_in_proj")        # (B, H, W)
        We = a.shape[-1]
        te = temb(t, We)[:, None].expand(-1, H, -1)
        at = lin(torch.cat([a, te], -1), W, "model.action_time_mlp_in")
        at = lin(at * torch.sigmoid(at), W, "model.action_time_mlp_out")
        h = torch.cat([s, at], dim=1)
        for l in range(ne):
            P = EX + f"layers.{l}."
            x = gemma_rms(h, W[P + "input_layernorm.weight"], eps)
            q = lin(x, W, P + "self_attn.q_proj", False)
            k = lin(x, W, P + "self_attn.k_proj", False)
            v = lin(x, W, P + "self_attn.v_proj", False)
            hq, hkv = q.shape[-1] // hd, k.shape[-1] // hd
            q = rope(q.reshape(B, H + 1, hq, hd).transpose(1, 2), spos, base)
            k = rope(k.reshape(B, H + 1, hkv, hd).transpose(1, 2), spos, base)
            v = v.reshape(B, H + 1, hkv, hd).transpose(1, 2)
            kk = torch.cat([cache_k[l], k], dim=2)
            vv = torch.cat([cache_v[l], v], dim=2)
            h = h + lin(attention(q, kk, vv, suffix_allowed), W, P + "self_attn.o_proj", False)
            x = gemma_rms(h, W[P + "post_attention_layernorm.weight"], eps)
            h = h + lin(gelu_tanh(lin(x, W, P + "mlp.gate_proj", False)) * lin(x, W, P + "mlp.up_proj", False),
                        W, P + "mlp.down_proj", False)
        h = gemma_rms(h, W[EX + "norm.weight"], eps)
        return lin(h[:, 1:], W, "model.action_out_proj")

    out["velocity"] = velocity(I["x_t"], I["t"])
    x = I["noise"].double()
    dt = -1.0 / K
    for step in range(K):
        t = torch.full((B,), 1.0 + step * dt, dtype=torch.float64)
        x = x + dt * velocity(x, t)
    out["chunk"] = x
    write_safetensors(out_path, out)


if __name__ == "__main__":
    main()
