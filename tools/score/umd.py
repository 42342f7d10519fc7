"""The UMD part-affordance protocols: which pixels are scored, and how, for one image.

`full` (AffordanceNet and later papers): for every affordance k present in the GT, WFb(pred_k, gt == k)
on the full 640x480 image. The widely copied MATLAB script never clears its per-image score array
between affordances, so values leak from one affordance into the next; here each (image, k) is scored on
its own.

`myers` (the dataset paper, Myers et al. 2015): crop rows 40..469 and columns 20..589 (MATLAB, 1-based)
of GT and prediction, resize by 0.5 with nearest neighbour (MATLAB `imresize(x, 0.5, 'nearest')` keeps
the 2nd, 4th, ... pixel of each axis), crop as the dataset's script does, and score the continuous
prediction there. The script's crop is `imcrop(x, getBBF(gt))`: `getBBF` is the union of the
`regionprops` boxes of `gt > 0`, whose corners lie on half pixels (`[x y w h]` = `[c0 - 0.5, r0 - 0.5,
c1 - c0 + 1, r1 - r0 + 1]`, 1-based), and `imcrop` keeps rows `round(y) .. round(y + h)` and columns
`round(x) .. round(x + w)` (MATLAB's round, halves away from zero), clipped to the image: one row and
one column more at the bottom and right than the tight box, unless the box touches that edge.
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
    """Tight bounding box of `gt > 0` as slices, None for an all-background GT."""
    rows = np.flatnonzero((gt > 0).any(axis=1))
    if rows.size == 0:
        return None
    cols = np.flatnonzero((gt > 0).any(axis=0))
    return slice(int(rows[0]), int(rows[-1]) + 1), slice(int(cols[0]), int(cols[-1]) + 1)


def get_bbf(gt: np.ndarray) -> tuple[float, float, float, float] | None:
    """The script's `getBBF`: the union of the regionprops boxes of `gt > 0`, MATLAB `[x y w h]`.

    regionprops puts a box's corners on pixel edges: a region over 1-based columns c0..c1 has
    x = c0 - 0.5 and width c1 - c0 + 1. The union of every component's box is the box of all of them.
    """
    tight = object_box(gt)
    if tight is None:
        return None
    rows, cols = tight
    # zero-based start s is 1-based s + 1, so x = (s + 1) - 0.5
    return cols.start + 0.5, rows.start + 0.5, float(cols.stop - cols.start), float(rows.stop - rows.start)


def matlab_round(v: float) -> int:
    """MATLAB's round: halves away from zero (Python's round takes halves to even)."""
    return int(np.sign(v) * np.floor(abs(v) + 0.5))


def imcrop_slices(shape: tuple[int, ...], rect: tuple[float, float, float, float]) -> tuple[slice, slice] | None:
    """The pixels MATLAB's `imcrop(a, [x y w h])` keeps (default spatial referencing), as zero-based slices.

    imcrop.m: r1 = round(y), r2 = round(y + h), c1 = round(x), c2 = round(x + w) (1-based, inclusive);
    None where the rectangle lies wholly outside the image, else clipped to 1..m and 1..n.
    """
    m, n = shape[0], shape[1]
    x, y, w, h = rect
    r1, r2 = matlab_round(y), matlab_round(y + h)
    c1, c2 = matlab_round(x), matlab_round(x + w)
    if r1 > m or r2 < 1 or c1 > n or c2 < 1:
        return None
    r1, r2, c1, c2 = max(r1, 1), min(r2, m), max(c1, 1), min(c2, n)
    return slice(r1 - 1, r2), slice(c1 - 1, c2)


def myers_box(gt_view: np.ndarray) -> tuple[slice, slice] | None:
    """`imcrop(gt, getBBF(gt))` of the dataset's script, on the cropped and resized GT."""
    rect = get_bbf(gt_view)
    return None if rect is None else imcrop_slices(gt_view.shape, rect)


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
        found = myers_box(g)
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
