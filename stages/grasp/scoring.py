"""Grasp scores and non-maximum suppression.

score = (w_fc * fc + w_c * centrality + w_s * support) / (w_fc + w_c + w_s), in [0, 1]:
- fc: GraspNet's friction score, 1.1 - mu, where mu is the smallest coefficient of the grid 0.1, 0.2, ..., 1.0
  at which the contact pair is force-closure (1.0 for a perfectly antipodal pair, 0.1 at mu = 1.0);
- centrality: 1 - distance of the grasp centre to the mask centroid / the mask's largest such distance
  (the term Dex-Net's analytic policy ranks by);
- support: how much of the finger pads touch the part, times the fraction of valid depth readings
  between the contacts.
"""

from __future__ import annotations

import numpy as np

MU_GRID = np.round(np.arange(1, 11) / 10.0, 1)  # GraspNet-1Billion's friction coefficients


def friction_score(min_mu: np.ndarray) -> np.ndarray:
    """1.1 - the smallest grid mu >= min_mu; 0 where the pair is not force-closure even at mu = 1."""
    idx = np.searchsorted(MU_GRID, np.asarray(min_mu, dtype=np.float64) - 1e-9, side="left")
    ok = idx < len(MU_GRID)
    return np.where(ok, 1.1 - MU_GRID[np.minimum(idx, len(MU_GRID) - 1)], 0.0)


def centrality(centres: np.ndarray, centroid: tuple[float, float], radius: float) -> np.ndarray:
    """1 at the mask's centroid, 0 at its farthest pixel (centres are (u, v) in the mask's pixels)."""
    d = np.hypot(centres[:, 0] - centroid[0], centres[:, 1] - centroid[1])
    return 1.0 - np.clip(d / radius, 0.0, 1.0)


def combine(
    fc: np.ndarray, centre: np.ndarray, support: np.ndarray, weights: tuple[float, float, float]
) -> np.ndarray:
    w = np.asarray(weights, dtype=np.float64)
    return (w[0] * fc + w[1] * centre + w[2] * support) / w.sum()


def nms(
    scores: np.ndarray, centres_m: np.ndarray, angles: np.ndarray, radius: float, angle_deg: float, k: int
) -> np.ndarray:
    """Greedy NMS: indices of up to k grasps, best first. A grasp is suppressed by a better one whose
    3-D centre is within `radius` (m) and whose axis is within `angle_deg` (axes are lines: mod pi).
    Works on the best 4k first and falls back to all of them when that leaves fewer than k."""
    order = np.lexsort((np.arange(len(scores)), -scores))
    if len(order) > 4 * k:
        keep = _greedy(order[: 4 * k], centres_m, angles, radius, angle_deg, k)
        if len(keep) >= k:
            return keep
    return _greedy(order, centres_m, angles, radius, angle_deg, k)


def _greedy(
    order: np.ndarray, centres_m: np.ndarray, angles: np.ndarray, radius: float, angle_deg: float, k: int
) -> np.ndarray:
    centres_m, angles = centres_m[order], angles[order]
    d2 = ((centres_m[:, None, :] - centres_m[None, :, :]) ** 2).sum(-1)
    da = np.abs(np.mod(angles[:, None] - angles[None, :] + np.pi / 2, np.pi) - np.pi / 2)
    close = (d2 < radius * radius) & (da < np.deg2rad(angle_deg))
    suppressed = np.zeros(len(order), dtype=bool)
    keep: list[int] = []
    for i in range(len(order)):
        if suppressed[i]:
            continue
        keep.append(i)
        if len(keep) >= k:
            break
        suppressed |= close[i]
    return order[np.asarray(keep, dtype=np.int64)]
