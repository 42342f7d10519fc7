"""Contact candidates and antipodal pairs from depth gradients inside the part mask (Dex-Net's sampler,
vectorised).

Dex-Net's `AntipodalDepthImageGraspSampler` compares every edge pixel with every other one and then
walks the survivors in a Python loop. Here each candidate casts a few rays across the part, within its
friction cone and the gripper's opening, so only pairs that can be antipodal are ever formed, and every
filter is an array operation. Work happens on a
crop around the mask, large enough for the open fingers.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy import ndimage

from stages.grasp.options import AntipodalOptions


@dataclass
class DepthView:
    """The crop of one depth image the planner works on (all arrays share the crop's shape)."""

    z: np.ndarray  # raw depth (m), missing readings filled from the nearest valid pixel
    zs: np.ndarray  # z smoothed (Gaussian, depth_sigma px)
    gu: np.ndarray  # d zs / du (m/px)
    gv: np.ndarray  # d zs / dv (m/px)
    valid: np.ndarray  # the raw reading was valid
    mask: np.ndarray  # the part mask
    x0: int  # crop offset in the full image (column); negative where the crop is padded
    y0: int  # crop offset in the full image (row)
    fx: float
    fy: float
    cx: float  # principal point in crop coordinates
    cy: float
    z_near: float  # a near depth of the part (2nd percentile, m): pixel extents never exceed its


class NoGrasp(Exception):
    """Why no grasp can be proposed; the planner turns it into GraspResult.reason."""


def valid_depth(depth: np.ndarray) -> np.ndarray:
    return np.isfinite(depth) & (depth > 0)


def make_view(
    depth: np.ndarray, mask: np.ndarray, intrinsics: tuple[float, ...], opts: AntipodalOptions
) -> DepthView:
    """Crop around the mask, fill holes, smooth and differentiate. Raises NoGrasp on unusable input."""
    if depth.ndim != 2 or mask.shape != depth.shape:
        raise NoGrasp(f"depth {depth.shape} and mask {mask.shape} differ in shape")
    fx, fy, cx, cy = (float(v) for v in intrinsics)
    if not (fx > 0 and fy > 0 and np.isfinite([fx, fy, cx, cy]).all()):
        raise NoGrasp(f"bad intrinsics {list(intrinsics)}")
    mask = mask.astype(bool)
    mask_u8 = mask.view(np.uint8)
    bx, by, bw, bh = cv2.boundingRect(mask_u8)
    area = int(cv2.countNonZero(mask_u8[by : by + bh, bx : bx + bw])) if bw and bh else 0
    if area < opts.min_mask_px:
        raise NoGrasp(f"part mask too small ({area} px < min_mask_px {opts.min_mask_px})")
    box_depth = depth[by : by + bh, bx : bx + bw]
    in_mask = valid_depth(box_depth) & mask[by : by + bh, bx : bx + bw]
    n_valid = int(in_mask.sum())
    if n_valid == 0:
        raise NoGrasp("no depth reading on the part mask (all zero or NaN)")
    if n_valid < max(opts.min_mask_px // 2, 0.2 * area):
        raise NoGrasp(f"too few depth readings on the part mask ({n_valid} of {area} px)")
    z_near = float(np.percentile(box_depth[in_mask], 2))
    reach = np.hypot(0.5 * opts.gripper_width + opts.finger_width, 0.5 * opts.finger_height)
    margin = int(np.ceil(reach * max(fx, fy) / z_near)) + 4
    h, w = depth.shape
    big_y0, big_y1, big_x0, big_x1 = by - margin, by + bh + margin, bx - margin, bx + bw + margin
    y0, y1, x0, x1 = max(0, big_y0), min(h, big_y1), max(0, big_x0), min(w, big_x1)
    raw = depth[y0:y1, x0:x1]
    valid = valid_depth(raw)
    z = np.where(valid, raw, 0).astype(np.float32)
    if not valid.all():
        _, (iy, ix) = ndimage.distance_transform_edt(~valid, return_indices=True)
        z = z[iy, ix]
    zs = cv2.GaussianBlur(z, (0, 0), opts.depth_sigma) if opts.depth_sigma > 0 else z
    gu = cv2.Sobel(zs, cv2.CV_32F, 1, 0, ksize=1, scale=0.5, borderType=cv2.BORDER_REPLICATE)
    gv = cv2.Sobel(zs, cv2.CV_32F, 0, 1, ksize=1, scale=0.5, borderType=cv2.BORDER_REPLICATE)
    part = mask[y0:y1, x0:x1]
    pad = ((y0 - big_y0, big_y1 - y1), (x0 - big_x0, big_x1 - x1))
    if any(p for pair in pad for p in pair):
        # Beyond the image border: depth 0 (nearer than any fingertip), so that a finger reaching there
        # collides and a grasp there is rejected, with no bounds checks downstream.
        z, zs, gu, gv = (np.pad(a, pad) for a in (z, zs, gu, gv))
        valid, part = np.pad(valid, pad), np.pad(part, pad)
    return DepthView(z, zs, gu, gv, valid, part, big_x0, big_y0, fx, fy, cx - big_x0, cy - big_y0, z_near)


@dataclass
class Edges:
    """Steep mask pixels (metric depth slope > edge_slope) and their outward normals.

    `steep` marks all of them (the targets a ray can hit); `pts`/`normals` are the sources, thinned
    across the edge band and subsampled to max_edges."""

    steep: np.ndarray  # (h, w) bool
    nu: np.ndarray  # (h, w) float32 unit outward normal, u component (0 off `steep`)
    nv: np.ndarray
    pts: np.ndarray  # (N, 2) float64 (u, v)
    normals: np.ndarray  # (N, 2) unit outward normals: the direction in which the depth grows


def edge_pixels(view: DepthView, opts: AntipodalOptions, rng: np.random.Generator) -> Edges:
    su = view.gu * view.fx / view.zs
    sv = view.gv * view.fy / view.zs
    slope2 = su * su + sv * sv
    steep = (slope2 > opts.edge_slope**2) & view.mask & view.valid
    mag = np.maximum(np.sqrt(view.gu * view.gu + view.gv * view.gv), 1e-12)
    nu = np.where(steep, view.gu / mag, 0).astype(np.float32)
    nv = np.where(steep, view.gv / mag, 0).astype(np.float32)
    vv, uu = np.nonzero(steep)
    # Thin the sources across the band: keep a pixel when the slope does not grow towards its inward
    # neighbour (against the gradient); the mask often ends before the ridge of the depth step.
    h, w = slope2.shape
    bu = np.clip(uu - np.rint(nu[vv, uu]).astype(np.int64), 0, w - 1)
    bv = np.clip(vv - np.rint(nv[vv, uu]).astype(np.int64), 0, h - 1)
    ridge = slope2[vv, uu] >= slope2[bv, bu]
    vv, uu = vv[ridge], uu[ridge]
    if len(uu) > opts.max_edges:
        keep = np.sort(rng.choice(len(uu), opts.max_edges, replace=False))
        vv, uu = vv[keep], uu[keep]
    pts = np.stack([uu, vv], axis=1).astype(np.float64)
    normals = np.stack([nu[vv, uu], nv[vv, uu]], axis=1).astype(np.float64)
    return Edges(steep, nu, nv, pts, normals)


def antipodal_pairs(
    view: DepthView, edges: Edges, opts: AntipodalOptions, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Contact pairs (a, b), each (M, 2) pixels (u, v): outward normals pointing away from each other
    within the friction cone, distance within the gripper's opening at the nearer contact's depth.

    Instead of comparing all pairs, each source casts a ray inward (against its normal) up to the
    opening and takes the first steep pixel on the ray whose normal lies in the friction cone around the
    ray. Near-duplicates (centre within 2 px, axis within 6 deg) keep the most antipodal pair."""
    empty = (np.zeros((0, 2)), np.zeros((0, 2)))
    pts, normals = edges.pts, edges.normals
    if len(pts) < 1:
        return empty
    h, w = view.mask.shape
    f = max(view.fx, view.fy)
    zc = np.maximum(view.zs[pts[:, 1].astype(np.int64), pts[:, 0].astype(np.int64)], view.z_near)
    max_px = (opts.gripper_width * f / zc).astype(np.float32)  # opening in pixels at each source's depth
    steps = np.arange(1, int(np.ceil(max_px.max())) + 1, dtype=np.float32)
    cos_a = np.float32(np.cos(np.arctan(opts.friction_coef)))
    du = (-normals[:, 0]).astype(np.float32)[:, None]
    dv = (-normals[:, 1]).astype(np.float32)[:, None]
    pu = np.rint(pts[:, 0].astype(np.float32)[:, None] + steps * du).astype(np.int32)  # (N, L)
    pv = np.rint(pts[:, 1].astype(np.float32)[:, None] + steps * dv).astype(np.int32)
    np.clip(pu, 0, w - 1, out=pu)
    np.clip(pv, 0, h - 1, out=pv)
    flat = pv * w + pu
    along = edges.nu.ravel()[flat] * du + edges.nv.ravel()[flat] * dv  # target normal along the ray
    ok = edges.steep.ravel()[flat] & (along >= cos_a) & (steps <= max_px[:, None])
    found = ok.any(axis=1)
    first = np.argmax(ok, axis=1)[found]
    src = np.nonzero(found)[0]
    a = pts[src]
    b = np.stack([pu[src, first], pv[src, first]], axis=1).astype(np.float64)
    if len(a) == 0:
        return empty
    # The exact antipodality of the pixel pair (rounding moves the partner off the ray).
    nb = np.stack([edges.nu[pv[src, first], pu[src, first]], edges.nv[pv[src, first], pu[src, first]]], 1)
    e = b - a
    dist = np.linalg.norm(e, axis=1)
    e /= np.maximum(dist, 1e-12)[:, None]
    quality = np.minimum(-(normals[src] * e).sum(1), (nb * e).sum(1))
    keep = quality >= cos_a
    a, b, quality = a[keep], b[keep], quality[keep]
    if len(a) == 0:
        return empty
    centre = 0.5 * (a + b)
    axis = b - a
    theta = np.mod(np.arctan2(axis[:, 1], axis[:, 0]), np.pi)
    key = (
        np.floor(centre[:, 0] / 2).astype(np.int64) * 1_000_003
        + np.floor(centre[:, 1] / 2).astype(np.int64) * 1009
        + (np.floor(theta / np.deg2rad(6)).astype(np.int64) % 30)
    )
    order = np.lexsort((np.arange(len(a)), -quality))
    _, first_idx = np.unique(key[order], return_index=True)
    sel = np.sort(order[first_idx])
    if len(sel) > opts.max_candidates:
        sel = np.sort(rng.choice(sel, opts.max_candidates, replace=False))
    return a[sel], b[sel]
