"""AGD20K metrics (KLD, SIM, NSS) and each published evaluation script's preprocessing.

The metric bodies follow the `utils/evaluation.py` shared by LOCATE (Li et al. 2023) and Cross-View-AG
(Luo et al. 2022) with eps = 1e-12. The variants differ only in what happens before:

- `locate`    (LOCATE test.py): pred resized to 224x224 (cv2 bilinear) then min-max normalised with
               +1e-10; GT / 255 resized to 224x224; NSS divides by sum(fix + 1e-12) (eps per pixel).
- `crossview` (Cross-View-AG CVPR test.py): pred and GT / 255 resized to 224x224, pred min-max
               normalised without eps; NSS divides by sum(fix + 1e-12).
- `extension` (Cross-View-AG+ extension test.py): GT / 255 at native size, pred resized to the GT's size
               when it differs, min-max normalised with +1e-12; NSS divides by sum(fix) + 1e-12.

A constant prediction (a failed record, an empty mask) is where the published code divides 0 by 0:
`crossview`'s min-max gives NaN, and NSS's std is 0 everywhere. Here the normalised map is then 0 and NSS
is 0 (a map that says nothing scores like chance); `constant_prediction` flags such items so the report
counts them.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

METRIC_EPS = 1e-12
VARIANTS = ("locate", "crossview", "extension")
METRICS = ("KLD", "SIM", "NSS")
CROP = 224
FIX_THRESHOLD = 0.1


@dataclass(frozen=True)
class Prepared:
    pred: np.ndarray  # float64, min-max normalised
    gt: np.ndarray  # float64, GT / 255 (resized as the variant does)
    constant_prediction: bool


def kld(pred: np.ndarray, gt: np.ndarray, eps: float = METRIC_EPS) -> float:
    """sum q * log(q / (p + eps) + eps), p and q the maps normalised to sum 1 (+eps)."""
    p = pred / (pred.sum() + eps)
    q = gt / (gt.sum() + eps)
    return float(np.sum(q * np.log(q / (p + eps) + eps)))


def sim(pred: np.ndarray, gt: np.ndarray, eps: float = METRIC_EPS) -> float:
    """Histogram intersection sum min(p, q) of the maps normalised to sum 1 (+eps)."""
    p = pred / (pred.sum() + eps)
    q = gt / (gt.sum() + eps)
    return float(np.sum(np.minimum(p, q)))


def nss(pred: np.ndarray, gt: np.ndarray, per_pixel_eps: bool = True, eps: float = METRIC_EPS) -> float:
    """Mean of the standardised prediction over the fixations (min-max normalised GT > 0.1).

    `per_pixel_eps` picks the denominator: sum(fix + eps) (LOCATE, Cross-View-AG) or sum(fix) + eps
    (the extension). A constant prediction gives 0 (see the module doc).
    """
    std = float(np.std(pred))
    if std == 0.0:
        return 0.0
    s = (pred - pred.mean()) / std
    g = (gt - gt.min()) / (gt.max() - gt.min() + eps)
    fix = (g > FIX_THRESHOLD).astype(np.float64)
    denom = float(np.sum(fix + eps)) if per_pixel_eps else float(np.sum(fix)) + eps
    return float(np.sum(s * fix) / denom)


def _minmax(x: np.ndarray, eps: float) -> tuple[np.ndarray, bool]:
    lo, hi = float(x.min()), float(x.max())
    if hi == lo:
        return np.zeros_like(x), True
    return (x - lo) / (hi - lo + eps), False


def _resize(x: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    if x.shape == shape:
        return x
    return cv2.resize(x, (shape[1], shape[0]), interpolation=cv2.INTER_LINEAR)


def prepare(pred: np.ndarray, gt_u8: np.ndarray, variant: str) -> Prepared:
    """Apply one published script's preprocessing to a prediction (any size) and a uint8 GT heatmap."""
    if variant not in VARIANTS:
        raise ValueError(f"unknown AGD20K variant {variant!r}; choose one of {', '.join(VARIANTS)}")
    if pred.ndim != 2 or gt_u8.ndim != 2:
        raise ValueError(f"prediction {pred.shape} and GT {gt_u8.shape} must be 2-D")
    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt_u8, dtype=np.float64) / 255.0
    if variant == "extension":
        pred, const = _minmax(_resize(pred, gt.shape), 1e-12)
        return Prepared(pred, gt, const)
    pred = _resize(pred, (CROP, CROP))
    gt = _resize(gt, (CROP, CROP))
    pred, const = _minmax(pred, 1e-10 if variant == "locate" else 0.0)
    return Prepared(pred, gt, const)


def scores(pred: np.ndarray, gt_u8: np.ndarray, variant: str) -> dict[str, float]:
    """KLD, SIM and NSS of one image under `variant`'s preprocessing."""
    p = prepare(pred, gt_u8, variant)
    return {
        "KLD": kld(p.pred, p.gt),
        "SIM": sim(p.pred, p.gt),
        "NSS": nss(p.pred, p.gt, per_pixel_eps=variant != "extension"),
    }


def mask_to_heatmap(mask: np.ndarray, sigma: float) -> np.ndarray:
    """A binary mask (or heatmap) as float64, Gaussian-smoothed with `sigma` px; 0 leaves it as is.

    The kernel spans +-3 sigma; the border is reflected (cv2's default), so mass is not lost at the edge.
    """
    x = np.asarray(mask, dtype=np.float64)
    if sigma < 0:
        raise ValueError(f"heatmap sigma must be >= 0, got {sigma}")
    if sigma == 0:
        return x
    k = 2 * int(np.ceil(3.0 * sigma)) + 1
    return cv2.GaussianBlur(x, (k, k), sigmaX=sigma, sigmaY=sigma, borderType=cv2.BORDER_REFLECT_101)
