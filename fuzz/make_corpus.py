#!/usr/bin/env python3
"""Writes the committed seed corpora under fuzz/corpus/<target>/ (deterministic;
standard library only). Re-run after changing it:  python3 fuzz/make_corpus.py

fuzz_safetensors:    valid files of every dtype, metadata, scalars, empty tensors,
                     the shipped normaliser file, and slightly broken ones
                     (truncated, header length past the end, overlapping tensors,
                     unknown dtype, negative or huge dimensions, bad JSON).
fuzz_tokenizer:      the shipped WordLevel tokenizer.json, small byte-level BPE
                     ones (string and pair merges, Digits, added tokens, padding),
                     and broken ones (wrong types, missing fields).
fuzz_rollout_reader: FuzzedDataProvider streams (the harness builds the HDF5
                     episode from them): zeros, 0xff, a few fixed pseudo-random ones.
fuzz_lerobot_config: policy folders in the harness's section format (see
                     fuzz/fuzz_lerobot_config.cpp): the shipped policy's config.json,
                     the model.safetensors header entries read_smolvla_config reads
                     (no weights), both processor files and their statistics, and
                     broken variants (bad metadata, zero sizes, missing or degenerate
                     statistics, bad modes, raw state files).
"""
import json
import os
import random
import shutil
import struct

ROOT = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(ROOT)
CORPUS = os.path.join(ROOT, "corpus")


def out_dir(target):
    d = os.path.join(CORPUS, target)
    if os.path.isdir(d):
        shutil.rmtree(d)
    os.makedirs(d)
    return d


def safetensors_bytes(tensors, metadata=None, pad=True, header_override=None):
    """tensors: list of (name, dtype, shape, raw bytes)."""
    header = {}
    if metadata is not None:
        header["__metadata__"] = metadata
    data = b""
    for name, dtype, shape, raw in tensors:
        header[name] = {"dtype": dtype, "shape": shape, "data_offsets": [len(data), len(data) + len(raw)]}
        data += raw
    text = json.dumps(header, separators=(",", ":")) if header_override is None else header_override
    text = text.encode()
    if pad:
        text += b" " * (-len(text) % 8)
    return struct.pack("<Q", len(text)) + text + data


def make_safetensors():
    d = out_dir("fuzz_safetensors")
    files = {}
    f32 = struct.pack("<6f", 0.0, -1.5, 2.25, float("inf"), float("nan"), 1e-40)
    files["f32_2x3"] = safetensors_bytes([("w", "F32", [2, 3], f32)], {"format": "pt"})
    files["all_dtypes"] = safetensors_bytes([
        ("a_f16", "F16", [2], struct.pack("<2H", 0x3C00, 0x7C00)),
        ("b_bf16", "BF16", [2], struct.pack("<2H", 0x3F80, 0x7FC0)),
        ("c_f64", "F64", [1], struct.pack("<d", 3.5)),
        ("d_i64", "I64", [2], struct.pack("<2q", -7, 2**40)),
        ("e_i32", "I32", [1], struct.pack("<i", -3)),
        ("f_i16", "I16", [1], struct.pack("<h", 300)),
        ("g_i8", "I8", [2], struct.pack("<2b", -1, 5)),
        ("h_u8", "U8", [2], bytes([0, 255])),
        ("i_bool", "BOOL", [2], bytes([0, 1])),
    ])
    files["scalar_and_empty"] = safetensors_bytes([("s", "F32", [], struct.pack("<f", 4.0)), ("e", "F32", [0, 3], b""),
                                                   ("z", "I64", [3, 0], b"")])
    files["metadata_only"] = safetensors_bytes([], {"guard.text.head_dim": "8", "note": "x"})
    files["empty_header"] = safetensors_bytes([], None, header_override="{}")
    files["unpadded"] = safetensors_bytes([("w", "F32", [1], struct.pack("<f", 1.0))], pad=False)
    good = files["f32_2x3"]
    files["truncated_data"] = good[:-4]
    files["truncated_header"] = good[:20]
    files["short_length"] = good[:5]
    files["length_past_end"] = struct.pack("<Q", 1 << 40) + good[8:]
    files["overlap"] = safetensors_bytes([], None, header_override=json.dumps({
        "a": {"dtype": "F32", "shape": [2], "data_offsets": [0, 8]},
        "b": {"dtype": "F32", "shape": [2], "data_offsets": [4, 12]}})) + bytes(12)
    files["bad_dtype"] = safetensors_bytes([("w", "F8", [1], b"\x00")])
    files["negative_dim"] = safetensors_bytes([], None, header_override=json.dumps({
        "w": {"dtype": "F32", "shape": [-1, 2], "data_offsets": [0, 0]}}))
    files["huge_dims_zero"] = safetensors_bytes([], None, header_override=json.dumps({
        "w": {"dtype": "F32", "shape": [4294967296, 2147483648, 0], "data_offsets": [0, 0]}}))
    files["size_mismatch"] = safetensors_bytes([], None, header_override=json.dumps({
        "w": {"dtype": "F32", "shape": [3], "data_offsets": [0, 8]}})) + bytes(8)
    files["bad_json"] = safetensors_bytes([], None, header_override='{"w": {"dtype": "F32", "shape": [1]')
    files["metadata_not_string"] = safetensors_bytes([], None, header_override='{"__metadata__": {"a": 1}}')
    files["offsets_not_ints"] = safetensors_bytes([], None, header_override=json.dumps({
        "w": {"dtype": "F32", "shape": [1], "data_offsets": [0.5, "4"]}})) + bytes(4)
    for name, data in files.items():
        with open(os.path.join(d, name + ".safetensors"), "wb") as f:
            f.write(data)
    shipped = os.path.join(REPO, "assets/policy/smolvla_tabletop_small/policy_preprocessor_step_0_normalizer_processor.safetensors")
    if os.path.exists(shipped):
        shutil.copy(shipped, os.path.join(d, "shipped_normalizer.safetensors"))


def make_tokenizer():
    d = out_dir("fuzz_tokenizer")
    files = {}
    shipped = os.path.join(REPO, "assets/policy/smolvla_tabletop_small/tokenizer.json")
    if os.path.exists(shipped):
        with open(shipped) as f:
            files["shipped_wordlevel"] = json.dumps(json.load(f), separators=(",", ":"))
    word = {
        "version": "1.0",
        "added_tokens": [{"id": 0, "content": "[PAD]", "special": True}, {"id": 2, "content": "\n", "special": True}],
        "pre_tokenizer": {"type": "Whitespace"},
        "padding": {"pad_id": 0, "pad_token": "[PAD]"},
        "model": {"type": "WordLevel", "vocab": {"[PAD]": 0, "[UNK]": 1, "\n": 2, "pick": 3, "cube": 4, "red": 5},
                  "unk_token": "[UNK]"},
    }
    files["wordlevel"] = json.dumps(word)
    b2u = {}
    n = 0
    for b in range(256):
        printable = (ord("!") <= b <= ord("~")) or (0xA1 <= b <= 0xAC) or (0xAE <= b <= 0xFF)
        b2u[b] = chr(b) if printable else chr(256 + n)
        if not printable:
            n += 1
    vocab = {b2u[b]: i for i, b in enumerate(range(256))}
    merges = ["p i", "pi c", "pic k", "\u0120 c", "\u0120c u", "\u0120cu be", "b e"]
    for m in merges:
        vocab.setdefault(m.replace(" ", ""), len(vocab))
    vocab.setdefault("<|im_end|>", len(vocab))
    bpe = {
        "version": "1.0",
        "added_tokens": [{"id": vocab["<|im_end|>"], "content": "<|im_end|>", "special": True}],
        "pre_tokenizer": {"type": "Sequence", "pretokenizers": [{"type": "Digits", "individual_digits": True},
                                                                {"type": "ByteLevel", "add_prefix_space": False}]},
        "decoder": {"type": "ByteLevel"},
        "model": {"type": "BPE", "vocab": vocab, "merges": merges, "unk_token": None},
    }
    files["bpe_bytelevel"] = json.dumps(bpe)
    small_vocab = {k: v for k, v in vocab.items() if v < 130 or len(k) > 1}
    bpe_pairs = dict(bpe, model={"type": "BPE", "vocab": small_vocab, "merges": [m.split(" ") for m in merges]})
    files["bpe_pair_merges"] = json.dumps(bpe_pairs)
    files["bpe_plain"] = json.dumps({"model": {"type": "BPE", "vocab": {"a": 0, "b": 1, "ab": 2, "<unk>": 3},
                                               "merges": ["a b"], "unk_token": "<unk>"}})
    files["bpe_decoder_null"] = json.dumps({"decoder": None, "pre_tokenizer": None,
                                            "model": {"type": "BPE", "vocab": {"a": 0}, "merges": []}})
    files["wrong_type"] = json.dumps({"model": {"type": "Unigram", "vocab": [["a", 0.0]]}})
    files["vocab_not_int"] = json.dumps({"model": {"type": "WordLevel", "vocab": {"a": "0"}}})
    files["merges_bad"] = json.dumps({"model": {"type": "BPE", "vocab": {"a": 0}, "merges": ["ab", [1, 2]]}})
    files["added_bad"] = json.dumps({"added_tokens": [{"id": -1, "content": ""}],
                                     "model": {"type": "WordLevel", "vocab": {"a": 0}}})
    files["padding_bad"] = json.dumps({"padding": {"pad_id": "x"}, "model": {"type": "WordLevel", "vocab": {"a": 0}}})
    files["vocab_extreme_ids"] = json.dumps({"model": {"type": "WordLevel", "vocab": {"a": 9223372036854775807, "b": -5},
                                                       "unk_token": "b"}})
    files["decoder_missing_bytelevel"] = json.dumps({"pre_tokenizer": {"type": "ByteLevel"},
                                                     "model": {"type": "BPE", "vocab": {"a": 0, "\u0120": 1},
                                                               "merges": []}})
    files["not_object"] = "[1, 2, 3]"
    files["truncated"] = files["wordlevel"][: len(files["wordlevel"]) // 2]
    for name, text in files.items():
        with open(os.path.join(d, name + ".json"), "w") as f:
            f.write(text)


def make_rollout():
    d = out_dir("fuzz_rollout_reader")
    rng = random.Random(29)
    seeds = {"zeros_64": bytes(64), "ones_64": b"\xff" * 64, "tiny": b"\x01\x02\x03"}
    for i, n in enumerate([32, 96, 160, 256, 512]):
        seeds["random_%d_%d" % (i, n)] = bytes(rng.randrange(256) for _ in range(n))
    for name, data in seeds.items():
        with open(os.path.join(d, name + ".bin"), "wb") as f:
            f.write(data)


LEROBOT_SEP = b"\n%%\n"


def read_st_header(path):
    with open(path, "rb") as f:
        n = struct.unpack("<Q", f.read(8))[0]
        header = json.loads(f.read(n))
        data = f.read()
    return header, data


def st_spec(header, data=None, keep=None):
    """A harness spec: entries without offsets (the harness lays them out), F32 data as lists."""
    vlm, expert = "model.vlm_with_expert.vlm.model.", "model.vlm_with_expert.lm_expert."
    spec = {}
    for k, e in header.items():
        if k == "__metadata__":
            spec[k] = e
            continue
        if keep is not None and not keep(k):
            continue
        alias = "$V." + k[len(vlm):] if k.startswith(vlm) else "$E." + k[len(expert):] if k.startswith(expert) else k
        entry = {"dtype": e["dtype"], "shape": e["shape"]}
        if data is not None and e["dtype"] == "F32":
            b, end = e["data_offsets"]
            entry["data"] = [float("%.6g" % v) for v in struct.unpack("<%df" % ((end - b) // 4), data[b:end])]
        spec[alias] = entry
    return spec


def config_keys(k):
    """The tensors read_smolvla_config reads (shapes and layer counts)."""
    leaves = ("layer_norm1.weight", "input_layernorm.weight")
    layer0 = ("mlp.fc1.weight", "self_attn.q_proj.weight", "self_attn.k_proj.weight", "mlp.gate_proj.weight")
    return (k.endswith(leaves) or (".layers.0." in k and k.endswith(layer0)) or "embeddings" in k or
            "modality_projection" in k or "embed_tokens" in k or k in ("model.state_proj.weight", "model.action_in_proj.weight"))


def compact(obj):
    return json.dumps(obj, separators=(",", ":")).encode()


def make_lerobot():
    d = out_dir("fuzz_lerobot_config")
    pol = os.path.join(REPO, "assets/policy/smolvla_tabletop_small")
    if not os.path.exists(os.path.join(pol, "model.safetensors")):
        return
    with open(os.path.join(pol, "config.json")) as f:
        cfg = json.load(f)
    model_header, _ = read_st_header(os.path.join(pol, "model.safetensors"))
    model = st_spec(model_header, keep=config_keys)
    procs = {}
    for side, step in (("pre", "policy_preprocessor_step_0_normalizer_processor"),
                       ("post", "policy_postprocessor_step_0_unnormalizer_processor")):
        with open(os.path.join(pol, "policy_%sprocessor.json" % side)) as f:
            procs[side] = json.load(f)
        h, data = read_st_header(os.path.join(pol, step + ".safetensors"))
        procs[side + "_state"] = st_spec(h, data)
        with open(os.path.join(pol, step + ".safetensors"), "rb") as f:
            procs[side + "_raw"] = f.read()

    def folder(c=cfg, m=model, pre=None, pre_state=None, post=None, post_state=None, n=6):
        pre = procs["pre"] if pre is None else pre
        post = procs["post"] if post is None else post
        pre_state = procs["pre_state"] if pre_state is None else pre_state
        post_state = procs["post_state"] if post_state is None else post_state
        parts = [c if isinstance(c, bytes) else compact(c), m if isinstance(m, bytes) else compact(m),
                 compact(pre), pre_state if isinstance(pre_state, bytes) else compact(pre_state),
                 compact(post), post_state if isinstance(post_state, bytes) else compact(post_state)]
        return LEROBOT_SEP.join(parts[:n])

    def edited(obj, fn):
        o = json.loads(json.dumps(obj))
        fn(o)
        return o

    def meta(key, value):
        return edited(model, lambda m: m["__metadata__"].__setitem__(key, value))

    def set_stat(state, key, index, value):
        return edited(state, lambda s: s[key]["data"].__setitem__(index, value))

    pe = "$V.vision_model.embeddings.patch_embedding.weight"
    files = {
        "shipped": folder(),
        "shipped_raw_states": folder(pre_state=procs["pre_raw"], post_state=procs["post_raw"]),
        "no_processors": folder(n=2),
        "config_only": folder(n=1),
        "meta_head_dim_0": folder(m=meta("guard.text.head_dim", "0")),
        "meta_n_heads_abc": folder(m=meta("guard.vision.n_heads", "abc")),
        "meta_eps_nan": folder(m=meta("guard.text.rms_norm_eps", "nan")),
        "patch_width_0": folder(m=edited(model, lambda m: m[pe]["shape"].__setitem__(0, 0))),
        "std_zero": folder(pre_state=set_stat(procs["pre_state"], "observation.state.std", 1, 0.0)),
        "mean_nan": folder(post_state=set_stat(procs["post_state"], "action.mean", 0, "nan")),
        "stat_short": folder(pre_state=edited(procs["pre_state"], lambda s: (s["action.std"].__setitem__("shape", [3]),
                                                                            s["action.std"]["data"].pop()))),
        "mode_bad": folder(c=edited(cfg, lambda c: c["normalization_mapping"].__setitem__("STATE", "Z_SCORE"))),
        "norm_map_bad": folder(pre=edited(procs["pre"], lambda p: p["steps"][0]["config"]["norm_map"].__setitem__(
            "ACTION", "Z_SCORE"))),
        "min_max": folder(c=edited(cfg, lambda c: c["normalization_mapping"].__setitem__("ACTION", "MIN_MAX")),
                          post=edited(procs["post"], lambda p: p["steps"][0]["config"]["norm_map"].__setitem__(
                              "ACTION", "MIN_MAX")),
                          post_state=edited(procs["post_state"], lambda s: s.update({
                              "action.min": {"dtype": "F32", "shape": [4], "data": [-1, -2, -3, -4]},
                              "action.max": {"dtype": "F32", "shape": [4], "data": [1, 2, 3, 4]}}))),
        "quantiles_no_pre": folder(c=edited(cfg, lambda c: c["normalization_mapping"].update(
                                       {"ACTION": "QUANTILES", "STATE": "IDENTITY"})),
                                   pre=edited(procs["pre"], lambda p: p.__setitem__("steps", [])),
                                   post=edited(procs["post"], lambda p: p["steps"][0]["config"]["norm_map"].__setitem__(
                                       "ACTION", "QUANTILES")),
                                   post_state={"action.q01": {"dtype": "F32", "shape": [4], "data": [0, 0, 0, 0]},
                                               "action.q99": {"dtype": "BF16", "shape": [4]}}),
        # a header declares any extent with a zero beside it (issue 29's fuzz findings 2 and 3)
        "huge_dims_zero": folder(m=edited(model, lambda m: (
            m["$V.vision_model.embeddings.position_embedding.weight"].__setitem__("shape", [2**63 - 1, 0]),
            m["$V.vision_model.encoder.layers.0.mlp.fc1.weight"].__setitem__("shape", [2**40, 0])))),
        "state_shape_string": folder(c=edited(cfg, lambda c: c["input_features"]["observation.state"].__setitem__(
            "shape", "4"))),
        "state_file_missing": folder(pre=edited(procs["pre"], lambda p: p["steps"][0].__setitem__(
            "state_file", "absent.safetensors"))),
        "not_smolvla": folder(c=edited(cfg, lambda c: c.__setitem__("type", "pi0"))),
        # issue 27: LeRobot's six-step preprocessor (a tokenizer step naming DIR/tokenizer/),
        # cameras in non-alphabetical order, and a setting that is refused by name
        "lerobot_pipeline": folder(pre=edited(procs["pre"], lambda p: p.__setitem__("steps", [
            {"registry_name": "rename_observations_processor", "config": {"rename_map": {}}},
            {"registry_name": "to_batch_processor", "config": {}},
            {"registry_name": "smolvla_new_line_processor", "config": {}},
            {"registry_name": "tokenizer_processor", "config": {"tokenizer_name": "tokenizer", "max_length": 16,
                                                                "padding": "max_length", "padding_side": "right"}},
            {"registry_name": "device_processor", "config": {"device": "cpu", "float_dtype": None}},
            p["steps"][0]]))),
        "camera_order": folder(c=edited(cfg, lambda c: c.__setitem__("input_features", dict(
            reversed(list(c["input_features"].items())))))),
        "special_tokens": folder(c=edited(cfg, lambda c: c.__setitem__("add_image_special_tokens", True))),
    }
    for name, data in files.items():
        with open(os.path.join(d, name + ".bin"), "wb") as f:
            f.write(data)


if __name__ == "__main__":
    make_safetensors()
    make_tokenizer()
    make_rollout()
    make_lerobot()
    total = 0
    for dp, _, fs in os.walk(CORPUS):
        for f in fs:
            total += os.path.getsize(os.path.join(dp, f))
    print("fuzz/corpus: %d bytes" % total)
