"""A literal, slow transcription of `WFb.m` for the scoring tests (full image, 2-D correlation by loops).

Kept apart from tools/score so that the fast implementation is checked against an independent reading
of the definition, step by step.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

EPS = 2.220446049250313e-16


def fspecial_gaussian_loops(size: int = 7, sigma: float = 5.0) -> np.ndarray:
    r = (size - 1) // 2
    h = np.empty((size, size))
    for i in range(size):
        for j in range(size):
            y, x = i - r, j - r
            h[i, j] = np.exp(-(x * x + y * y) / (2 * sigma * sigma))
    h[h < EPS * h.max()] = 0
    return h / h.sum()


def imfilter_zero(a: np.ndarray, k: np.ndarray) -> np.ndarray:
    """MATLAB imfilter default: correlation, zero padding, same size."""
    r = k.shape[0] // 2
    p = np.zeros((a.shape[0] + 2 * r, a.shape[1] + 2 * r))
    p[r:-r, r:-r] = a
    out = np.zeros_like(a, dtype=np.float64)
    for di in range(k.shape[0]):
        for dj in range(k.shape[1]):
            out += k[di, dj] * p[di : di + a.shape[0], dj : dj + a.shape[1]]
    return out


def steps(fg: np.ndarray, gt: np.ndarray) -> dict[str, np.ndarray | float]:
    """Every intermediate of WFb.m (beta^2 = 1), as named there."""
    fg = fg.astype(np.float64)
    dgt = gt.astype(np.float64)
    e = np.abs(fg - dgt)
    dst, idxt = ndimage.distance_transform_edt(~gt, return_indices=True)
    et = e.copy()
    out_gt = ~gt
    et[out_gt] = e[idxt[0][out_gt], idxt[1][out_gt]]
    k = fspecial_gaussian_loops()
    ea = imfilter_zero(et, k)
    min_e_ea = e.copy()
    sel = gt & (ea < e)
    min_e_ea[sel] = ea[sel]
    b = np.ones(gt.shape)
    b[out_gt] = 2 - 1 * np.exp(np.log(1 - 0.5) / 5 * dst[out_gt])
    ew = min_e_ea * b
    tpw = dgt.sum() - ew[gt].sum()
    fpw = ew[out_gt].sum()
    r = 1 - ew[gt].mean()
    p = tpw / (EPS + tpw + fpw)
    q = 2 * r * p / (EPS + r + p)
    return {
        "E": e,
        "Dst": dst,
        "IDXT": idxt,
        "Et": et,
        "EA": ea,
        "MIN_E_EA": min_e_ea,
        "B": b,
        "Ew": ew,
        "TPw": tpw,
        "FPw": fpw,
        "R": r,
        "P": p,
        "Q": q,
    }


def wfb_reference(fg: np.ndarray, gt: np.ndarray) -> float:
    return float(steps(fg, gt)["Q"])


# The reference's own building blocks, checked against hand-computed values.


def test_fspecial_gaussian_values():
    k = fspecial_gaussian_loops()
    assert k.shape == (7, 7)
    assert abs(k.sum() - 1) < 1e-15
    # centre / corner = exp(18 / 50): the corner is 3 px away on both axes
    assert abs(k[3, 3] / k[0, 0] - np.exp(18 / 50)) < 1e-12
    # sum of exp(-(x^2+y^2)/50) over the 7x7 grid = (1 + 2(e^-.02 + e^-.08 + e^-.18))^2 = 6.47717^2
    assert abs(1 / k[3, 3] - 6.477170**2) < 1e-3


def test_imfilter_zero_padding_at_corner():
    a = np.ones((10, 10))
    k = fspecial_gaussian_loops()
    out = imfilter_zero(a, k)
    assert abs(out[5, 5] - 1) < 1e-15  # interior: the whole kernel
    assert abs(out[0, 0] - k[3:, 3:].sum()) < 1e-15  # corner: one quadrant, the rest is zero padding
