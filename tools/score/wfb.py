"""The weighted F-measure F^w_beta of Margolin et al. (CVPR 2014), as the original `WFb.m` computes it.

The fast path gives the same value as the full-image definition (to rounding, ~1e-15) but works on the
smallest crop where that is exact:

- Outside GT, `E` is the prediction itself, so `Ew = FG * B` is non-zero only where `FG > 0`.
- `EA` is only read on GT pixels, and a 7x7 kernel reads `Et` at most 3 pixels away from them.
- Every GT pixel lies inside the crop, so each pixel's nearest GT pixel (and distance) does too.

So the crop is the bounding box of (GT grown by 3 px) and (FG > 0), clipped to the image. Where the crop
touches the image border the zero padding of `imfilter` is the image's own; elsewhere the filter only
reads real pixels for the GT pixels it matters on. The distance transform is scipy's (same algorithm and
tie-breaking as the common Python port, which matters: at equidistant GT pixels the choice of index
changes `Et`); the 7x7 Gaussian is applied as two 7-tap passes (`cv2.sepFilter2D`, float64, zero
border), which equals the 2-D `fspecial('gaussian', 7, 5)` kernel up to rounding.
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
    h, w = gt.shape

    e = np.abs(fg - gt)
    # Nearest GT pixel of every pixel (itself on GT), as one flat index into the crop.
    iy, ix = ndimage.distance_transform_edt(~gt, return_distances=False, return_indices=True)
    nearest = iy * w + ix
    et = e.ravel()[nearest.ravel()].reshape(h, w)  # Et = E on GT, E[IDXT] outside
    ea = cv2.sepFilter2D(et, cv2.CV_64F, _G, _G, borderType=cv2.BORDER_CONSTANT)

    e_gt = e[gt]
    ew_gt = np.minimum(e_gt, ea[gt])  # MIN_E_EA on GT (B = 1 there)

    fp = (~gt) & (fg > 0.0)
    if fp.any():
        ry, rx = np.nonzero(fp)
        dy = (ry - iy[ry, rx]).astype(np.float64)
        dx = (rx - ix[ry, rx]).astype(np.float64)
        dst = np.sqrt(dy * dy + dx * dx)
        fpw = float(np.sum(e[ry, rx] * (2.0 - np.exp(B_DECAY * dst))))
    else:
        fpw = 0.0

    n_gt = float(e_gt.size)
    sum_ew_gt = float(ew_gt.sum())
    tpw = n_gt - sum_ew_gt
    recall = 1.0 - sum_ew_gt / n_gt
    precision = tpw / (EPS + tpw + fpw)
    return float((1.0 + beta2) * recall * precision / (EPS + recall + beta2 * precision))
