"""The weighted F-measure F^w_beta of Margolin et al. (CVPR 2014), as the original `WFb.m` computes it.

The fast path gives the same value as the full-image definition (to rounding, ~1e-15) but works on the
smallest crop where that is exact:

- Outside GT, `E` is the prediction itself, so `Ew = FG * B` is non-zero only where `FG > 0`.
- `EA` is only read on GT pixels, and a 7x7 kernel reads `Et` at most 3 pixels away from them.
- Every GT pixel lies inside the crop, so each pixel's nearest GT pixel (and distance) does too.

So the crop is the bounding box of (GT grown by 3 px) and (FG > 0), clipped to the image. Where the crop
touches the image border the zero padding of `imfilter` is the image's own; elsewhere the filter only
reads real pixels for the GT pixels it matters on. The 7x7 Gaussian is applied as two 7-tap passes
(`cv2.sepFilter2D`, float64, zero border), equal to `fspecial('gaussian', 7, 5)` up to rounding.

Which nearest GT pixel `Et` copies matters where several are equidistant. The reference is scipy's
`distance_transform_edt` (what the usual Python port calls): among the nearest GT pixels it returns the
one with the smallest column, then the smallest row (its second pass keeps the first minimum along each
row, its first pass the first along each column; `tests/test_score_wfb.py` checks this by brute force).
Two exact ways to get the same `Et` and distances, chosen by GT area (same values either way):

- small GT: scipy's feature transform itself, on the crop (the crop holds every GT pixel, so its
  indices equal the full frame's);
- large GT (scipy's cost grows with it): OpenCV's exact distance transform (`DIST_MASK_PRECISE`;
  squared distances are integers, recovered exactly from its float32 output), then, for the pixels
  within 3 px of GT only (the only ones `EA` reads), the nearest GT pixel found among the offsets of
  that squared length, taken in (column, row) order -- the same tie rule.
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy import ndimage

EPS = float(np.finfo(np.float64).eps)  # MATLAB eps = 2.220446049250313e-16
KERNEL_SIZE = 7
KERNEL_SIGMA = 5.0
HALF = KERNEL_SIZE // 2
B_DECAY = np.log(0.5) / 5.0  # B = 2 - exp(log(1 - 0.5) / 5 * Dst)
LARGE_GT = 40_000  # GT pixels; above this the OpenCV path is faster (scipy's cost grows with GT area)

# Offsets to a nearest GT pixel from a pixel within HALF px (Chebyshev) of GT: squared length <= 2 HALF^2,
# grouped by squared length, each group in scipy's tie order (column first, then row).
_REACH = int(np.ceil(np.sqrt(2.0) * HALF))
_OFFSETS: dict[int, list[tuple[int, int]]] = {}
for _dx in range(-_REACH, _REACH + 1):
    for _dy in range(-_REACH, _REACH + 1):
        if 0 < _dx * _dx + _dy * _dy <= 2 * HALF * HALF:
            _OFFSETS.setdefault(_dx * _dx + _dy * _dy, []).append((_dx, _dy))
for _group in _OFFSETS.values():
    _group.sort()
_BOX = np.ones((KERNEL_SIZE, KERNEL_SIZE), np.uint8)


def fspecial_gaussian(size: int = KERNEL_SIZE, sigma: float = KERNEL_SIGMA) -> np.ndarray:
    """MATLAB `fspecial('gaussian', size, sigma)`: the 2-D kernel, tiny values zeroed, sum 1."""
    r = (size - 1) / 2.0
    y, x = np.mgrid[-r : r + 1, -r : r + 1]
    h = np.exp(-(x * x + y * y) / (2.0 * sigma * sigma))
    h[h < EPS * h.max()] = 0.0
    return h / h.sum()


def gaussian_1d(size: int = KERNEL_SIZE, sigma: float = KERNEL_SIGMA) -> np.ndarray:
    """The 1-D factor g with outer(g, g) == fspecial_gaussian(size, sigma) (to rounding)."""
    r = (size - 1) / 2.0
    x = np.arange(-r, r + 1)
    g = np.exp(-(x * x) / (2.0 * sigma * sigma))
    return g / g.sum()


_G = gaussian_1d()


def _check(fg: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    fg = np.asarray(fg)
    gt = np.asarray(gt)
    if fg.shape != gt.shape or fg.ndim != 2:
        raise ValueError(f"prediction {fg.shape} and GT {gt.shape} must be 2-D arrays of one shape")
    if gt.dtype != np.bool_:
        raise ValueError(f"GT must be boolean, got {gt.dtype}")
    fg = fg.astype(np.float64, copy=False)
    if fg.size and (fg.min() < 0.0 or fg.max() > 1.0):
        raise ValueError(f"prediction must lie in [0, 1], got [{fg.min()}, {fg.max()}]")
    if not gt.any():
        raise ValueError("the weighted F-measure is undefined for an empty GT")
    return fg, gt


def crop_box(fg: np.ndarray, gt: np.ndarray) -> tuple[int, int, int, int]:
    """(r0, r1, c0, c1): the smallest window on which the weighted F-measure is exact (see module doc)."""
    h, w = gt.shape
    rows = np.flatnonzero(gt.any(axis=1))
    cols = np.flatnonzero(gt.any(axis=0))
    r0, r1 = rows[0] - HALF, rows[-1] + HALF + 1
    c0, c1 = cols[0] - HALF, cols[-1] + HALF + 1
    pos = fg > 0.0
    prow = np.flatnonzero(pos.any(axis=1))
    if prow.size:
        pcol = np.flatnonzero(pos.any(axis=0))
        r0, r1 = min(r0, prow[0]), max(r1, prow[-1] + 1)
        c0, c1 = min(c0, pcol[0]), max(c1, pcol[-1] + 1)
    return max(int(r0), 0), min(int(r1), h), max(int(c0), 0), min(int(c1), w)


def wfb(fg: np.ndarray, gt: np.ndarray, beta2: float = 1.0) -> float:
    """Weighted F-measure of a prediction `fg` (values in [0, 1]) against a boolean `gt`.

    Raises ValueError on an empty GT (undefined) or a prediction outside [0, 1].
    """
    fg, gt = _check(fg, gt)
    r0, r1, c0, c1 = crop_box(fg, gt)
    fg = fg[r0:r1, c0:c1]
    gt = gt[r0:r1, c0:c1]

    e = fg.copy()
    np.subtract(1.0, fg, out=e, where=gt)  # E = |FG - GT|
    ry, rx = np.nonzero((~gt) & (fg > 0.0))  # false-positive pixels: the only ones with Ew > 0 outside GT
    # OpenCV's float32 distances give exact squared distances while those stay below 2^22
    exact_f32 = gt.shape[0] ** 2 + gt.shape[1] ** 2 < 2**22
    nearest = _nearest_opencv if exact_f32 and np.count_nonzero(gt) > LARGE_GT else _nearest_scipy
    et, dst_fp = nearest(e, gt, ry, rx)
    ea = cv2.sepFilter2D(et, cv2.CV_64F, _G, _G, borderType=cv2.BORDER_CONSTANT)

    n_gt = float(np.count_nonzero(gt))
    sum_ew_gt = float(np.sum(np.minimum(e, ea), where=gt))  # MIN_E_EA on GT (B = 1 there)
    fpw = float(np.sum(e[ry, rx] * (2.0 - np.exp(B_DECAY * dst_fp))))

    tpw = n_gt - sum_ew_gt
    recall = 1.0 - sum_ew_gt / n_gt
    precision = tpw / (EPS + tpw + fpw)
    return float((1.0 + beta2) * recall * precision / (EPS + recall + beta2 * precision))


def _nearest_scipy(e: np.ndarray, gt: np.ndarray, ry: np.ndarray, rx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(Et, Dst at the pixels ry, rx) from scipy's feature transform."""
    h, w = gt.shape
    iy, ix = ndimage.distance_transform_edt(~gt, return_distances=False, return_indices=True)
    et = e.ravel()[(iy * w + ix).ravel()].reshape(h, w)  # Et = E on GT (own index), E[IDXT] outside
    dy = (ry - iy[ry, rx]).astype(np.float64)
    dx = (rx - ix[ry, rx]).astype(np.float64)
    return et, np.sqrt(dy * dy + dx * dx)


def _nearest_opencv(e: np.ndarray, gt: np.ndarray, ry: np.ndarray, rx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(Et where EA reads it, Dst at ry, rx) from OpenCV's exact distance transform; same values as scipy.

    Et is E on GT and E at the nearest GT pixel within HALF px of GT; elsewhere it is never read on GT.
    """
    d = cv2.distanceTransform((~gt).view(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    g8 = gt.view(np.uint8)
    by, bx = np.nonzero(cv2.dilate(g8, _BOX, borderType=cv2.BORDER_CONSTANT, borderValue=0) > g8)
    d2 = np.rint(np.square(d[by, bx], dtype=np.float64)).astype(np.int64)
    r = _REACH
    gt_pad = np.pad(gt, r)
    et = e.copy()  # right on GT; band pixels are overwritten below; the rest is never read on GT
    for k, offsets in _OFFSETS.items():
        idx = np.flatnonzero(d2 == k)
        if idx.size == 0:
            continue
        yy, xx = by[idx], bx[idx]
        value = np.empty(idx.size)
        found = np.zeros(idx.size, bool)
        for dx, dy in offsets:  # (column, row) order: the first GT pixel found is scipy's choice
            hit = gt_pad[yy + (r + dy), xx + (r + dx)] & ~found
            value[hit] = e[yy[hit] + dy, xx[hit] + dx]  # a GT pixel: inside the crop
            found |= hit
        if not found.all():  # cannot happen for an exact distance transform; never guess
            raise RuntimeError("no GT pixel at the distance OpenCV reported")
        et[by[idx], bx[idx]] = value
    return et, np.sqrt(np.rint(np.square(d[ry, rx], dtype=np.float64)))
