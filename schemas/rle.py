"""COCO run-length encoding of binary masks, in the format pycocotools reads.

A stage that encodes a mask another stage of the same process will read back (segment -> quality) may
keep it (`encode_mask(..., keep=True)`): `decode_mask(rle, shared=True)` then returns that array, read-only,
instead of decoding it again. The kept masks are bounded in bytes and emptied with `forget_masks()` (a
stage actor does at the start of every batch).
"""

from __future__ import annotations

from collections import OrderedDict
from typing import Any

import numpy as np
from pycocotools import mask as mask_utils

KEPT_BYTES = 64 * 1024 * 1024
_kept: OrderedDict[tuple, np.ndarray] = OrderedDict()
_kept_bytes = 0


def _key(rle: dict[str, Any]) -> tuple:
    counts = rle["counts"]
    return int(rle["size"][0]), int(rle["size"][1]), counts.decode("ascii") if isinstance(counts, bytes) else counts


def encode_mask(mask: np.ndarray, *, keep: bool = False) -> dict[str, Any]:
    """A HxW boolean mask to {"size": [h, w], "counts": str}. With `keep`, the mask is kept for a
    `decode_mask(..., shared=True)` of this process (the caller must not change it afterwards)."""
    global _kept_bytes
    if mask.ndim != 2:
        raise ValueError(f"mask must be 2-D, got shape {mask.shape}")
    # A bool mask is already 0/1 bytes: viewed as uint8, it is copied once (into column order), not twice.
    as_bytes = mask.view(np.uint8) if mask.dtype == np.bool_ else mask.astype(np.uint8)
    rle = mask_utils.encode(np.asfortranarray(as_bytes))
    out = {"size": [int(rle["size"][0]), int(rle["size"][1])], "counts": rle["counts"].decode("ascii")}
    if keep and mask.dtype == np.bool_ and mask.nbytes <= KEPT_BYTES:
        view = mask.view()
        view.flags.writeable = False
        key = _key(out)
        if key not in _kept:
            _kept[key] = view
            _kept_bytes += view.nbytes
            while _kept_bytes > KEPT_BYTES:
                _kept_bytes -= _kept.popitem(last=False)[1].nbytes
    return out


def forget_masks() -> None:
    """Drop the masks kept by `encode_mask(..., keep=True)`."""
    global _kept_bytes
    _kept.clear()
    _kept_bytes = 0


def to_coco(rle: dict[str, Any]) -> dict[str, Any]:
    """Our record form (counts as str) to the form pycocotools' C API takes (counts as bytes)."""
    counts = rle["counts"]
    return {"size": list(rle["size"]), "counts": counts.encode("ascii") if isinstance(counts, str) else counts}


def decode_mask(rle: dict[str, Any], *, shared: bool = False) -> np.ndarray:
    """{"size", "counts"} back to a HxW boolean mask. With `shared`, a mask this process kept when it
    encoded the same RLE (read-only; the same pixels, since the encoding is lossless), else a decode."""
    if shared:
        kept = _kept.get(_key(rle))
        if kept is not None:
            return kept
    return mask_utils.decode(to_coco(rle)).view(bool)  # pycocotools writes 0/1 bytes: a valid bool array


def mask_bounds(rle: dict[str, Any]) -> tuple[int, int, int, int] | None:
    """(x0, y0, x1, y1), the smallest box that holds the mask's set pixels, read from the RLE without
    decoding it; None for an empty mask."""
    x, y, w, h = (int(v) for v in mask_utils.toBbox(to_coco(rle)))
    return (x, y, x + w, y + h) if w and h else None


def mask_area(rle: dict[str, Any]) -> int:
    return int(mask_utils.area(to_coco(rle)))
