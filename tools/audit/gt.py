"""The ground truth of a record, when its manifest row has one: to outline it and to give an IoU.

UMD `label.mat`: the pixels whose label id is the task's; AGD20K GT png: the pixels above 0 (the same
reading as the `gt` segmenter, so a `gt` run shows IoU 1 everywhere).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from schemas.vocab import UMD_AFFORDANCE_IDS
from storage.datafiles import load_label


def gt_mask(rec: dict[str, Any], shape: tuple[int, int] | None) -> np.ndarray | None:
    """HxW bool ground truth of the record's task; None when it has none. A broken file raises InputError."""
    path = rec.get("label_path")
    if not path:
        return None
    if str(path).endswith(".mat"):
        if rec.get("task") not in UMD_AFFORDANCE_IDS:
            return None
        return load_label(path, shape) == UMD_AFFORDANCE_IDS[rec["task"]]
    return load_label(path, shape) > 0


def iou(pred: np.ndarray | None, gt: np.ndarray) -> float:
    """Intersection over union; no prediction counts as empty; 1.0 when both are empty."""
    if pred is None:
        pred = np.zeros_like(gt)
    union = np.logical_or(pred, gt).sum()
    return float(np.logical_and(pred, gt).sum() / union) if union else 1.0
