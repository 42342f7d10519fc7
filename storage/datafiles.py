"""Reading a work item's files. Every failure is an InputError that names the file.

Several stages read the same files of an item (the detector, the segmenter and the grasp planner);
a small per-process cache of decoded files, keyed by path, size and mtime, keeps that to one decode.
Callers get a copy, so they may change it.
"""

from __future__ import annotations

import os
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from schemas.vocab import UMD_AFFORDANCES
from storage.errors import InputError

_UMD_IDS = np.array([0, *UMD_AFFORDANCES], dtype=np.int64)


_CACHE_SIZE = 24
_cache: OrderedDict[tuple, np.ndarray] = OrderedDict()


def _cached(kind: str, p: Path, decode: Callable[[Path], np.ndarray]) -> np.ndarray:
    st = os.stat(p)
    key = (kind, str(p), st.st_size, st.st_mtime_ns)
    hit = _cache.get(key)
    if hit is None:
        hit = decode(p)
        _cache[key] = hit
        if len(_cache) > _CACHE_SIZE:
            _cache.popitem(last=False)
    else:
        _cache.move_to_end(key)
    return hit.copy()


def _exists(path: str | None, what: str) -> Path:
    if not path:
        raise InputError(f"no {what} path")
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{what} file not found: {path}")
    return p


def load_rgb(path: str | None) -> np.ndarray:
    """HxWx3 uint8 RGB."""
    return _cached("rgb", _exists(path, "rgb"), _decode_rgb)


def _decode_rgb(p: Path) -> np.ndarray:
    img = cv2.imread(str(p), cv2.IMREAD_COLOR)
    if img is None or img.size == 0:
        raise InputError(f"rgb file is not a readable image: {p}")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def load_depth(path: str | None, shape: tuple[int, int] | None = None) -> np.ndarray:
    """HxW float32 metres from a uint16 millimetre PNG; 0 (no reading) stays 0."""
    raw = _cached("depth", _exists(path, "depth"), _decode_depth)
    if shape is not None and raw.shape != tuple(shape):
        raise InputError(f"depth {path} is {raw.shape[1]}x{raw.shape[0]}, the rgb is {shape[1]}x{shape[0]}")
    return raw.astype(np.float32) / 1000.0


def _decode_depth(p: Path) -> np.ndarray:
    raw = cv2.imread(str(p), cv2.IMREAD_ANYDEPTH)
    if raw is None or raw.ndim != 2:
        raise InputError(f"depth file is not a single-channel image: {p}")
    return raw


def load_label(path: str | None, shape: tuple[int, int] | None = None) -> np.ndarray:
    """Ground truth as an HxW array: UMD label.mat `gt_label` (uint8 ids) or a GT png (uint8 0-255)."""
    label = _cached("label", _exists(path, "label"), _decode_label)
    if shape is not None and label.shape != tuple(shape):
        h, w = label.shape
        raise InputError(f"label {path} is {w}x{h}, the rgb is {shape[1]}x{shape[0]}")
    return label


def _decode_label(p: Path) -> np.ndarray:
    if p.suffix == ".mat":
        from scipy.io import loadmat

        try:
            data = loadmat(str(p))
        except Exception as exc:  # noqa: BLE001 - scipy raises many types for a broken file
            raise InputError(f"label file {p} cannot be read: {type(exc).__name__}: {exc}") from exc
        if "gt_label" not in data:
            raise InputError(f"label file {p} has no gt_label variable")
        label = np.asarray(data["gt_label"])
        if label.ndim != 2:
            raise InputError(f"label file {p}: gt_label has shape {label.shape}, expected HxW")
        fractional = label.dtype.kind == "f" and not np.all(label == np.round(label))
        if label.size and (fractional or label.min() < 0 or label.max() > _UMD_IDS[-1]):
            bad = np.setdiff1d(np.unique(label), _UMD_IDS)
            raise InputError(f"label file {p}: unknown label id(s) {bad.tolist()[:8]} (UMD ids are 0-7)")
        label = label.astype(np.uint8)
    else:
        label = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if label is None:
            raise InputError(f"label file is not a readable image: {p}")
    return label


def check_depth(path: str | None, shape: tuple[int, int]) -> None:
    """Cheap check of a depth file from its header (no decode): it exists, opens, is single-channel, and
    has the rgb's size."""
    from PIL import Image, UnidentifiedImageError

    p = _exists(path, "depth")
    try:
        with Image.open(p) as img:
            (w, h), bands = img.size, len(img.getbands())
    except (UnidentifiedImageError, OSError) as exc:
        raise InputError(f"depth file is not a readable image: {path}") from exc
    if bands != 1:
        raise InputError(f"depth file is not a single-channel image: {path}")
    if (h, w) != tuple(shape):
        raise InputError(f"depth {path} is {w}x{h}, the rgb is {shape[1]}x{shape[0]}")
