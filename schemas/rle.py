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
    if mask.dtype == np.bool_ and mask.size:
        rle = mask_utils.frPyObjects({"counts": run_lengths(mask), "size": list(mask.shape)}, *mask.shape)
    else:
        rle = mask_utils.encode(np.asfortranarray(mask.astype(np.uint8)))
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


def pixel_bounds(mask: np.ndarray) -> tuple[int, int, int, int] | None:
    """(x0, y0, x1, y1), the smallest box that holds a 2-D mask's set pixels; None for an empty mask. From
    two reductions (any row, any column), several times faster than the coordinates of every pixel."""
    rows = np.flatnonzero(mask.any(axis=1))
    if not len(rows):
        return None
    cols = np.flatnonzero(mask.any(axis=0))
    return int(cols[0]), int(rows[0]), int(cols[-1]) + 1, int(rows[-1]) + 1


def run_lengths(mask: np.ndarray) -> list[int]:
    """The uncompressed COCO counts of a non-empty 2-D bool mask (alternating runs of 0s and 1s in column
    order, starting with 0s), found from the window that holds its set pixels: a part mask covers a small
    share of the image, and a pass over the whole image in column order (a transposed copy) costs ~10x more."""
    h, w = mask.shape
    bounds = pixel_bounds(mask)
    if bounds is None:
        return [h * w]
    x0, y0, x1, y1 = bounds
    # The window's columns, each between two unset pixels, in one flat run: a step up starts a run of 1s,
    # a step down ends it.
    tall = y1 - y0 + 2
    padded = np.zeros((x1 - x0, tall), dtype=np.int8)
    padded[:, 1:-1] = mask[y0:y1, x0:x1].T
    steps = np.diff(padded.ravel())
    at = np.flatnonzero(steps) + 1  # positions (in `padded`) of a run's first 1 or first 0 after it
    at = (x0 + at // tall) * h + y0 + at % tall - 1  # the same positions in the whole image's column order
    starts, ends = at[0::2], at[1::2]
    # A run that ends at the bottom of a column where the next column's run starts at its top is one run.
    joined = ends[:-1] == starts[1:]
    if joined.any():
        starts, ends = starts[np.r_[True, ~joined]], ends[np.r_[~joined, True]]
    counts = np.empty(2 * len(starts) + 1, dtype=np.int64)
    counts[0] = starts[0]
    counts[1::2] = ends - starts
    counts[2:-1:2] = starts[1:] - ends[:-1]
    counts[-1] = h * w - ends[-1]
    return (counts if counts[-1] else counts[:-1]).tolist()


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
