"""The UMD part-affordance protocols: which pixels are scored, and how, for one image.

`full` (AffordanceNet and later papers): for every affordance k present in the GT, WFb(pred_k, gt == k)
on the full 640x480 image. The widely copied MATLAB script never clears its per-image score array
between affordances, so values leak from one affordance into the next; here each (image, k) is scored on
its own.

`myers` (the dataset paper, Myers et al. 2015): crop rows 40..469 and columns 20..589 (MATLAB, 1-based)
of GT and prediction, resize by 0.5 with nearest neighbour (MATLAB `imresize(x, 0.5, 'nearest')` keeps
the 2nd, 4th, ... pixel of each axis), crop to the bounding box of `gt > 0`, and score the continuous
prediction there.
"""

from __future__ import annotations

import numpy as np

from schemas.vocab import UMD_AFFORDANCE_IDS
from tools.score.wfb import wfb

PROTOCOLS = ("full", "myers")
MYERS_ROWS = slice(39, 469)  # MATLAB 40:469
MYERS_COLS = slice(19, 589)  # MATLAB 20:589


def myers_view(x: np.ndarray) -> np.ndarray:
    """Crop + nearest 0.5x resize of the Myers protocol (215x285 for a 480x640 frame)."""
    return x[MYERS_ROWS, MYERS_COLS][1::2, 1::2]


def object_box(gt: np.ndarray) -> tuple[slice, slice] | None:
    """Bounding box of `gt > 0` as slices, None for an all-background GT."""
    rows = np.flatnonzero((gt > 0).any(axis=1))
    if rows.size == 0:
        return None
    cols = np.flatnonzero((gt > 0).any(axis=0))
    return slice(int(rows[0]), int(rows[-1]) + 1), slice(int(cols[0]), int(cols[-1]) + 1)


def task_id(task: str) -> int:
    if task not in UMD_AFFORDANCE_IDS:
        raise ValueError(f"{task!r} is not a UMD affordance ({', '.join(UMD_AFFORDANCE_IDS)})")
    return UMD_AFFORDANCE_IDS[task]


def score_image(preds: dict[str, np.ndarray | None], gt: np.ndarray, protocol: str = "full") -> dict[str, float | None]:
    """WFb per task for one image. `preds[task]` is an HxW map in [0, 1] (None = all zeros).

    A task whose affordance does not occur in this GT gets None (the protocol does not score it).
    """
    if protocol not in PROTOCOLS:
        raise ValueError(f"unknown UMD protocol {protocol!r}; choose one of {', '.join(PROTOCOLS)}")
    for task, p in preds.items():
        if p is not None and p.shape != gt.shape:
            raise ValueError(f"prediction for {task!r} is {p.shape[1]}x{p.shape[0]}, GT is {gt.shape[1]}x{gt.shape[0]}")
    view = (lambda x: x) if protocol == "full" else myers_view
    g = view(gt)
    box = (slice(None), slice(None))
    if protocol == "myers":
        found = object_box(g)
        if found is None:
            return {t: None for t in preds}
        box = found
        g = g[box]
    out: dict[str, float | None] = {}
    for task, p in preds.items():
        target = g == task_id(task)
        if not target.any():
            out[task] = None
            continue
        fg = np.zeros(target.shape) if p is None else np.asarray(view(p), dtype=np.float64)[box]
        out[task] = wfb(fg, target)
    return out
