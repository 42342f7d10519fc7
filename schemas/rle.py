"""COCO run-length encoding of binary masks, in the format pycocotools reads."""

from __future__ import annotations

from typing import Any

import numpy as np
from pycocotools import mask as mask_utils


def encode_mask(mask: np.ndarray) -> dict[str, Any]:
    """A HxW boolean mask to {"size": [h, w], "counts": str}."""
    if mask.ndim != 2:
        raise ValueError(f"mask must be 2-D, got shape {mask.shape}")
    rle = mask_utils.encode(np.asfortranarray(mask.astype(np.uint8)))
    return {"size": [int(rle["size"][0]), int(rle["size"][1])], "counts": rle["counts"].decode("ascii")}


def to_coco(rle: dict[str, Any]) -> dict[str, Any]:
    """Our record form (counts as str) to the form pycocotools' C API takes (counts as bytes)."""
    counts = rle["counts"]
    return {"size": list(rle["size"]), "counts": counts.encode("ascii") if isinstance(counts, str) else counts}


def decode_mask(rle: dict[str, Any]) -> np.ndarray:
    """{"size", "counts"} back to a HxW boolean mask."""
    return mask_utils.decode(to_coco(rle)).astype(bool)


def mask_area(rle: dict[str, Any]) -> int:
    return int(mask_utils.area(to_coco(rle)))
