"""Modality labels of a prefix cache from its layout (which positions are which camera, the language)."""

from ._core import TokenKind


def kinds_from_ranges(n_positions, visual=(), language=(), pad_mask=None):
    """Labels for N cache positions: [start, end) ranges of visual and language tokens;
    everything else is "other" (e.g. SmolVLA's state token). pad_mask (N,) bool, True = real
    token (LeRobot's prefix_pad_masks row): positions where it is False become padding, so a
    missing camera or the language padding is never selected or ablated."""
    kinds = [TokenKind.other] * int(n_positions)
    for kind, ranges in ((TokenKind.visual, visual), (TokenKind.language, language)):
        for start, end in ranges:
            if not 0 <= start <= end <= n_positions:
                raise ValueError(f"kinds_from_ranges: range [{start}, {end}) outside 0..{n_positions}")
            for i in range(start, end):
                if kinds[i] != TokenKind.other:
                    raise ValueError(f"kinds_from_ranges: position {i} is in two ranges")
                kinds[i] = kind
    if pad_mask is not None:
        mask = [bool(v) for v in pad_mask.reshape(-1).tolist()] if hasattr(pad_mask, "reshape") else list(pad_mask)
        if len(mask) != n_positions:
            raise ValueError(f"kinds_from_ranges: pad_mask has {len(mask)} entries for {n_positions} positions")
        kinds = [k if m else TokenKind.padding for k, m in zip(kinds, mask)]
    return kinds
