#!/usr/bin/python3
"""Independent reference for GUARD's C++ SmolVLA (run with Debian's python3-torch).

Reads a LeRobot-layout checkpoint folder (config.json + model.safetensors, parsed
here with struct/json/numpy, no safetensors package) and an inputs file, rebuilds
the model from the tensors with plain torch functional ops written from the
published LeRobot semantics (explicit index formula for the pixel shuffle,
cumsum-based 2-D masks, repeat_interleave GQA, explicit RoPE), and writes
expected outputs to a safetensors file:

  prefix.k.<l>, prefix.v.<l>   (B, Hkv, N, D) prefix KV cache, keys post-RoPE
  velocity                     (B, H, A) v(x_t, t) under that cache
  chunk                        (B, H, A) after num_steps Euler steps from `noise`

Usage: smolvla_reference.py CHECKPOINT_DIR INPUTS.safetensors OUT.safetensors [--expert-bf16]
  --expert-bf16: the action expert as LeRobot runs it, in bfloat16: every expert linear
  layer takes bf16 inputs and weights (its output back in float32, attention and norms in
  float32) and reads the prefix cache rounded to bf16; the prefix itself stays float32.
Inputs: images (B,C,3,S,S), tokens (B,L) (I64), token_mask (B,L) (0/1), state (B,max_state_dim),
        x_t (B,H,A), t (B), noise (B,H,A), camera_present (C) (0/1).
"""
import json
import math
import struct
import sys

import numpy as np
import torch
import torch.nn.functional as F

DT = {"F32": (np.float32, 4), "F16": (np.float16, 2), "BF16": (None, 2), "F64": (np.float64, 8),
      "I64": (np.int64, 8), "I32": (np.int32, 4), "U8": (np.uint8, 1)}


def read_safetensors(path):
    with open(path, "rb") as f:
        raw = f.read()
    n = struct.unpack("<Q", raw[:8])[0]
    header = json.loads(raw[8:8 + n].decode("utf-8"))
    meta = header.pop("__metadata__", {})
    base = 8 + n
    out = {}
    for name, e in header.items():
        b, en = e["data_offsets"]
        buf = raw[base + b: base + en]
        if e["dtype"] == "BF16":
            u = np.frombuffer(buf, dtype=np.uint16).astype(np.uint32) << 16
            arr = u.view(np.float32)
        else:
            arr = np.frombuffer(buf, dtype=DT[e["dtype"]][0])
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


def canon(sd):
    return {(k if k.startswith("model.") else "model." + k): v.float() for k, v in sd.items()}


def rms(x, w, eps):
    return w * (x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + eps))


def rope(x, pos, base):
    # x (B, S, H, D) ; LeRobot apply_rope: rotate halves with timescale base^(2i/D)
    d = x.shape[-1]
    half = d // 2
    freq = (2.0 / d) * torch.arange(half, dtype=torch.float32)
    timescale = base ** freq
    rad = pos.to(torch.float32)[..., None] / timescale[None, :]  # (S, half)
    rad = rad[None, :, None, :]
    s, c = torch.sin(rad), torch.cos(rad)
    x1, x2 = x[..., :half], x[..., half:]
    return torch.cat([x1 * c - x2 * s, x2 * c + x1 * s], dim=-1)


def attend(q, k, v, mask2d, n_kv):
    # q (B, S, Hq, D), k/v (B, M, Hkv, D), mask2d (S, M) bool
    hq = q.shape[2]
    k = k.repeat_interleave(hq // n_kv, dim=2)
    v = v.repeat_interleave(hq // n_kv, dim=2)
    qt, kt, vt = q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2)
    att = torch.matmul(qt, kt.transpose(2, 3)) * (q.shape[-1] ** -0.5)
    att = torch.where(mask2d[None, None], att, torch.tensor(torch.finfo(torch.float32).min))
    p = torch.softmax(att, dim=-1)
    o = torch.matmul(p, vt).transpose(1, 2)
    return o.reshape(o.shape[0], o.shape[1], -1)


def pixel_shuffle_explicit(x, s):
    # out[t = r2*(w/s)+c2][rr*D*s + cc*D + d] = x[(r2*s+rr)*w + (c2*s+cc)][d]
    b, p, d = x.shape
    h = w = int(round(math.sqrt(p)))
    out = torch.empty(b, p // (s * s), d * s * s)
    for r2 in range(h // s):
        for c2 in range(w // s):
            t = r2 * (w // s) + c2
            for rr in range(s):
                for cc in range(s):
                    src = (r2 * s + rr) * w + (c2 * s + cc)
                    j = rr * d * s + cc * d
                    out[:, t, j:j + d] = x[:, src, :]
    return out


def main():
    ckpt, inputs_path, out_path = sys.argv[1:4]
    bf16 = "--expert-bf16" in sys.argv[4:]
    cfg = json.load(open(f"{ckpt}/config.json"))
    W, meta = read_safetensors(f"{ckpt}/model.safetensors")
    W = canon(W)
    I, _ = read_safetensors(inputs_path)
    VL = "model.vlm_with_expert.vlm.model."
    EX = "model.vlm_with_expert.lm_expert."
    head_dim = int(meta.get("guard.text.head_dim", 64))
    v_heads = int(meta.get("guard.vision.n_heads", 12))
    txt_eps = float(meta.get("guard.text.rms_norm_eps", 1e-5))
    vis_eps = float(meta.get("guard.vision.layer_norm_eps", 1e-6))
    n_vlm = cfg["num_vlm_layers"]
    every = cfg["self_attn_every_n_layers"]
    chunk = cfg["chunk_size"]
    steps = cfg["num_steps"]

    images = I["images"].float()
    B, C = images.shape[:2]
    present = I["camera_present"].bool()
    # ---- vision tower, per camera ----
    pw = W[VL + "vision_model.embeddings.patch_embedding.weight"]
    patch = pw.shape[2]
    img_tokens = []
    for c in range(C):
        x = F.conv2d(images[:, c], pw, W[VL + "vision_model.embeddings.patch_embedding.bias"], stride=patch)
        x = x.flatten(2).transpose(1, 2) + W[VL + "vision_model.embeddings.position_embedding.weight"][None]
        vw = x.shape[-1]
        li = 0
        while f"{VL}vision_model.encoder.layers.{li}.layer_norm1.weight" in W:
            P = f"{VL}vision_model.encoder.layers.{li}."
            h = F.layer_norm(x, (vw,), W[P + "layer_norm1.weight"], W[P + "layer_norm1.bias"], vis_eps)
            q = F.linear(h, W[P + "self_attn.q_proj.weight"], W[P + "self_attn.q_proj.bias"])
            k = F.linear(h, W[P + "self_attn.k_proj.weight"], W[P + "self_attn.k_proj.bias"])
            v = F.linear(h, W[P + "self_attn.v_proj.weight"], W[P + "self_attn.v_proj.bias"])
            sh = (B, x.shape[1], v_heads, vw // v_heads)
            full = torch.ones(x.shape[1], x.shape[1], dtype=torch.bool)
            a = attend(q.view(sh), k.view(sh), v.view(sh), full, v_heads)
            x = x + F.linear(a, W[P + "self_attn.out_proj.weight"], W[P + "self_attn.out_proj.bias"])
            h = F.layer_norm(x, (vw,), W[P + "layer_norm2.weight"], W[P + "layer_norm2.bias"], vis_eps)
            h = F.gelu(F.linear(h, W[P + "mlp.fc1.weight"], W[P + "mlp.fc1.bias"]), approximate="tanh")
            x = x + F.linear(h, W[P + "mlp.fc2.weight"], W[P + "mlp.fc2.bias"])
            li += 1
        x = F.layer_norm(x, (vw,), W[VL + "vision_model.post_layernorm.weight"], W[VL + "vision_model.post_layernorm.bias"], vis_eps)
        proj = W[VL + "connector.modality_projection.proj.weight"]
        s = int(round(math.sqrt(proj.shape[1] / vw)))
        x = F.linear(pixel_shuffle_explicit(x, s), proj)
        img_tokens.append(x * math.sqrt(x.shape[-1]))
    E = img_tokens[0].shape[-1]
    T = img_tokens[0].shape[1]
    emb_tab = W[VL + "text_model.embed_tokens.weight"]
    tokens = I["tokens"].long()
    lang = emb_tab[tokens] * math.sqrt(E)
    state = F.linear(I["state"].float(), W["model.state_proj.weight"], W["model.state_proj.bias"])[:, None]
    embs = torch.cat(img_tokens + [lang, state], dim=1)
    # LeRobot's pad and attention masks: pad per token; att 0 for image/lang, 1 for the state.
    pad = torch.cat([present[c].expand(B, T) for c in range(C)] + [I["token_mask"].bool(), torch.ones(B, 1, dtype=torch.bool)], 1)
    att = torch.cat([torch.zeros(B, C * T + tokens.shape[1], dtype=torch.long), torch.ones(B, 1, dtype=torch.long)], 1)
    cum = torch.cumsum(att, 1)
    mask2d = (cum[:, None, :] <= cum[:, :, None]) & (pad[:, None, :] & pad[:, :, None])
    mask2d = mask2d[0]
    pos = torch.cumsum(pad.long(), 1)[0] - 1
    n_valid = int(pad[0].sum())

    hq = W[VL + "text_model.layers.0.self_attn.q_proj.weight"].shape[0] // head_dim
    hkv = W[VL + "text_model.layers.0.self_attn.k_proj.weight"].shape[0] // head_dim
    out = {}
    cache_k, cache_v = [], []
    h = embs
    N = embs.shape[1]
    for l in range(n_vlm):
        P = f"{VL}text_model.layers.{l}."
        x = rms(h, W[P + "input_layernorm.weight"], txt_eps)
        q = rope(F.linear(x, W[P + "self_attn.q_proj.weight"]).view(B, N, hq, head_dim), pos, 10000.0)
        k = rope(F.linear(x, W[P + "self_attn.k_proj.weight"]).view(B, N, hkv, head_dim), pos, 10000.0)
        v = F.linear(x, W[P + "self_attn.v_proj.weight"]).view(B, N, hkv, head_dim)
        cache_k.append(k)
        cache_v.append(v)
        out[f"prefix.k.{l}"] = k.transpose(1, 2)
        out[f"prefix.v.{l}"] = v.transpose(1, 2)
        h = h + F.linear(attend(q, k, v, mask2d, hkv), W[P + "self_attn.o_proj.weight"])
        h = h + mlp(rms(h, W[P + "post_attention_layernorm.weight"], txt_eps), W, P)

    prefix_valid = pad[0]

    def elin(x, w):  # an expert linear layer (bf16 with --expert-bf16)
        return F.linear(x.bfloat16(), w.bfloat16()).float() if bf16 else F.linear(x, w)

    def cached(c):
        return c.bfloat16().float() if bf16 else c

    def velocity(x_t, t):
        width = W["model.action_in_proj.weight"].shape[0]
        a = F.linear(x_t, W["model.action_in_proj.weight"], W["model.action_in_proj.bias"])
        frac = torch.linspace(0.0, 1.0, width // 2, dtype=torch.float64)
        period = cfg["min_period"] * (cfg["max_period"] / cfg["min_period"]) ** frac
        arg = (1.0 / period * 2 * math.pi)[None, :] * t.double()[:, None]
        temb = torch.cat([torch.sin(arg), torch.cos(arg)], 1).float()[:, None].expand_as(a)
        hh = F.linear(torch.cat([a, temb], 2), W["model.action_time_mlp_in.weight"], W["model.action_time_mlp_in.bias"])
        hh = F.linear(F.silu(hh), W["model.action_time_mlp_out.weight"], W["model.action_time_mlp_out.bias"])
        H = hh.shape[1]
        suffix_pos = n_valid + torch.arange(H)
        causal = torch.tril(torch.ones(H, H, dtype=torch.bool))
        pre = prefix_valid[None, :].expand(H, N)
        for l in range(n_vlm):
            P = f"{EX}layers.{l}."
            x = rms(hh, W[P + "input_layernorm.weight"], txt_eps)
            q = elin(x, W[P + "self_attn.q_proj.weight"]).view(B, H, -1, head_dim)
            eq = q.shape[2]
            if every > 0 and l % every == 0:
                k = rope(elin(x, W[P + "self_attn.k_proj.weight"]).view(B, H, hkv, head_dim), suffix_pos, 10000.0)
                v = elin(x, W[P + "self_attn.v_proj.weight"]).view(B, H, hkv, head_dim)
                q = rope(q, suffix_pos, 10000.0)
                kk = torch.cat([cached(cache_k[l]), k], 1)
                vv = torch.cat([cached(cache_v[l]), v], 1)
                o = attend(q, kk, vv, torch.cat([pre, causal], 1), hkv)
            else:
                ck = cached(cache_k[l]).reshape(B, N, -1)
                cv = cached(cache_v[l]).reshape(B, N, -1)
                k = elin(ck, W[P + "self_attn.k_proj.weight"]).view(B, N, hkv, head_dim)
                v = elin(cv, W[P + "self_attn.v_proj.weight"]).view(B, N, hkv, head_dim)
                q = rope(q, torch.arange(H), 10000.0)
                o = attend(q, k, v, pre, hkv)
            hh = hh + elin(o, W[P + "self_attn.o_proj.weight"])
            hh = hh + mlp(rms(hh, W[P + "post_attention_layernorm.weight"], txt_eps), W, P, elin)
        hh = rms(hh, W[EX + "norm.weight"], txt_eps)
        return F.linear(hh, W["model.action_out_proj.weight"], W["model.action_out_proj.bias"])

    with torch.no_grad():
        out["velocity"] = velocity(I["x_t"].float(), I["t"].float())
        x = I["noise"].float()
        dt = -1.0 / steps
        for k in range(steps):
            t = torch.full((B,), 1.0 + k * dt)
            x = x + dt * velocity(x, t)
        out["chunk"] = x
    write_safetensors(out_path, out)


def mlp(x, W, P, lin=F.linear):
    return lin(F.silu(lin(x, W[P + "mlp.gate_proj.weight"])) * lin(x, W[P + "mlp.up_proj.weight"]),
               W[P + "mlp.down_proj.weight"])


if __name__ == "__main__":
    main()
