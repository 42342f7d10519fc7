"""Reading a work item's files. Every failure is an InputError that names the file."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from schemas.vocab import UMD_AFFORDANCES
from stages.errors import InputError

_UMD_IDS = np.array([0, *UMD_AFFORDANCES], dtype=np.int64)


def _exists(path: str | None, what: str) -> Path:
    if not path:
        raise InputError(f"no {what} path")
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{what} file not found: {path}")
    return p


def load_rgb(path: str | None) -> np.ndarray:
    """HxWx3 uint8 RGB."""
    p = _exists(path, "rgb")
    img = cv2.imread(str(p), cv2.IMREAD_COLOR)
    if img is None or img.size == 0:
        raise InputError(f"rgb file is not a readable image: {path}")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def load_depth(path: str | None, shape: tuple[int, int] | None = None) -> np.ndarray:
    """HxW float32 metres from a uint16 millimetre PNG; 0 (no reading) stays 0."""
    p = _exists(path, "depth")
    raw = cv2.imread(str(p), cv2.IMREAD_ANYDEPTH)
    if raw is None or raw.ndim != 2:
        raise InputError(f"depth file is not a single-channel image: {path}")
    if shape is not None and raw.shape != tuple(shape):
        raise InputError(f"depth {path} is {raw.shape[1]}x{raw.shape[0]}, the rgb is {shape[1]}x{shape[0]}")
    return raw.astype(np.float32) / 1000.0


def load_label(path: str | None, shape: tuple[int, int] | None = None) -> np.ndarray:
    """Ground truth as an HxW array: UMD label.mat `gt_label` (uint8 ids) or a GT png (uint8 0-255)."""
    p = _exists(path, "label")
    if p.suffix == ".mat":
        from scipy.io import loadmat

        try:
            data = loadmat(str(p))
        except Exception as exc:  # noqa: BLE001 - scipy raises many types for a broken file
            raise InputError(f"label file {path} cannot be read: {type(exc).__name__}: {exc}") from exc
        if "gt_label" not in data:
            raise InputError(f"label file {path} has no gt_label variable")
        label = np.asarray(data["gt_label"])
        if label.ndim != 2:
            raise InputError(f"label file {path}: gt_label has shape {label.shape}, expected HxW")
        bad = np.setdiff1d(np.unique(label), _UMD_IDS)
        if bad.size:
            raise InputError(f"label file {path}: unknown label id(s) {bad.tolist()} (UMD ids are 0-7)")
        label = label.astype(np.uint8)
    else:
        label = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if label is None:
            raise InputError(f"label file is not a readable image: {path}")
    if shape is not None and label.shape != tuple(shape):
        h, w = label.shape
        raise InputError(f"label {path} is {w}x{h}, the rgb is {shape[1]}x{shape[0]}")
    return label


def image_size(path: str | None) -> tuple[int, int]:
    """(height, width) of the rgb image."""
    img = load_rgb(path)
    return int(img.shape[0]), int(img.shape[1])
