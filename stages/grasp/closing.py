"""Grasp depth, finger collision and jaw closing for many candidate axes at once.

For each candidate (a centre and a closing axis in the image) the two fingers are modelled as boxes of
finger_width x finger_height (m) that reach along the approach (the camera's z) down to the fingertips,
at gripper_width / 2 from the centre; a surface point is under a finger when its own depth puts it
there. The fingertip depth is `depth_offset` below the top of the part, raised until every surface
under the open fingers is `clearance` farther. The jaws then close along the axis over the depth image:
a jaw stops at the first pixel under its pad that is nearer than the fingertips. The gripper is centred
between the two stops and checked again; the stopping pixels are the contacts, and their depth-gradient
normals give the smallest friction coefficient at which the pair is force-closure.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

import numpy as np

from stages.grasp.candidates import DepthView
from stages.grasp.options import AntipodalOptions

PAD_SAMPLES = 5  # samples across a finger pad (along the grasp's z axis)


@dataclass
class Closed:
    """Candidates that closed on the part, force-closure at friction_coef (arrays share the first axis)."""

    p1: np.ndarray  # (M, 2) contact of jaw 1 (u, v), crop pixels, at the jaw face
    p2: np.ndarray  # (M, 2) contact of jaw 2
    z1: np.ndarray  # (M,) depth of the contacts (m)
    z2: np.ndarray
    z_top: np.ndarray  # (M,) nearest depth of the part between the contacts (m)
    tip: np.ndarray  # (M,) fingertip depth (m)
    min_mu: np.ndarray  # (M,) smallest friction coefficient at which the pair is force-closure
    support: np.ndarray  # (M,) pad contact fraction x valid-depth fraction, in [0, 1]
    axis: np.ndarray  # (M, 2) unit jaw axis (pixels), from jaw 1 to jaw 2
    centre: np.ndarray  # (M, 2) the gripper's centre (pixels): midway between where the jaws stop
    index: np.ndarray  # (M,) positions of these candidates in the input pairs
    rejected: Counter  # why the other candidates were dropped

    def __len__(self) -> int:
        return len(self.tip)


PAD_ROWS = np.linspace(-0.5, 0.5, PAD_SAMPLES).astype(np.float32)  # pad rows, in finger heights
MID = PAD_SAMPLES // 2


def pick_rows(touch1: np.ndarray, touch2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pad rows (M,) for the two contacts: a row both pads touch (nearest the pad centre) when there is
    one, so that the contact line runs along the closing axis; else the touching rows closest together."""
    cost = np.where(touch1[:, :, None] & touch2[:, None, :], _PAIR_COST, np.inf).reshape(len(touch1), -1)
    best = np.argmin(cost, axis=1)
    return best // PAD_SAMPLES, best % PAD_SAMPLES


_K = np.arange(PAD_SAMPLES)
_PAIR_COST = (
    np.abs(_K[:, None] - _K[None, :]) * 10.0 + np.abs(_K - MID)[:, None] + np.abs(_K - MID)[None, :]
)[None]


def close_jaws(view: DepthView, a_pts: np.ndarray, b_pts: np.ndarray, opts: AntipodalOptions) -> Closed:
    """Close the jaws on every candidate axis from contact guess a_pts (jaw 1 side) to b_pts (jaw 2).

    Positions are sampled on a (candidate, pad row, step along the axis) grid at 1 px steps. Fingers
    reaching beyond the image meet the crop's zero-depth padding and fail the room check."""
    h, w = view.z.shape
    fx, fy = view.fx, view.fy
    n = len(a_pts)
    du, dv = b_pts[:, 0] - a_pts[:, 0], b_pts[:, 1] - a_pts[:, 1]
    length = np.sqrt(du * du + dv * dv)
    au, av = du / length, dv / length  # closing axis; the pad runs along (-av, au)
    cu, cv_ = a_pts[:, 0] + 0.5 * du, a_pts[:, 1] + 0.5 * dv
    z_c = np.maximum(view.z[(cv_ + 0.5).astype(np.intp), (cu + 0.5).astype(np.intp)], view.z_near)
    f_ax = 1.0 / np.sqrt((au / fx) ** 2 + (av / fy) ** 2)  # px per (m / depth) along the axis
    f_pp = 1.0 / np.sqrt((av / fx) ** 2 + (au / fy) ** 2)  # ... and along the pad
    off = PAD_ROWS[None, :] * (opts.finger_height * f_pp / z_c).astype(np.float32)[:, None]  # (M, K)
    outer = 0.5 * opts.gripper_width + opts.finger_width  # the fingers' outer faces (m from the centre)
    shift_max = 0.15 * opts.gripper_width * f_ax / z_c  # how far the gripper may move to centre (px)
    smax = int(np.ceil(outer * f_ax.max() / view.z_near + shift_max.max()))
    s = np.arange(-smax, smax + 1, dtype=np.float32)

    # (M, K, S) sample pixels as flat crop indices: the axis line's pixel plus the pad row's offset
    # (each rounded on its own, within a pixel of the exact position).
    line = np.rint(cv_[:, None] + s * av[:, None]).astype(np.int32) * w
    line += np.rint(cu[:, None] + s * au[:, None]).astype(np.int32)  # (M, S)
    pad = np.rint(off * au[:, None]).astype(np.int32) * w
    pad += np.rint(-off * av[:, None]).astype(np.int32)  # (M, K)
    flat = line[:, None, :] + pad[:, :, None]
    np.clip(flat, 0, h * w - 1, out=flat)  # a no-op: the crop's margin covers the fingers' reach
    zq = view.z.ravel()[flat]
    z_top = np.where(np.abs(s) <= 0.5 * length[:, None], zq[:, MID, :], np.inf).min(axis=1).astype(np.float64)
    inner = 0.5 * opts.gripper_width

    def close(centre: np.ndarray, rows: slice = slice(None)):
        """Fingertip depth and jaw stops for grippers centred `centre` px along the axis from c0.

        A sample's surface point lies |s - centre| * depth / f metres from the gripper's centre: the
        fingers (prisms along the approach) hold [gripper_width / 2, + finger_width] at every depth,
        so whether a pixel is under a finger or between the jaws depends on its own depth. As depth
        bounds per (candidate, step): under a finger when lo <= depth <= hi, between the jaws below lo."""
        scale = np.maximum(np.abs(s[None, :] - centre[:, None]) / f_ax[:, None], 1e-12)  # (M, S)
        lo = (inner / scale).astype(np.float32)[:, None, :]
        hi = (outer / scale).astype(np.float32)[:, None, :]
        z = zq[:, rows, :]
        finger = z >= lo
        finger &= z <= hi
        z_floor = np.min(z, axis=(1, 2), where=finger, initial=np.inf)
        tip = np.minimum(z_top + opts.depth_offset, z_floor - opts.clearance)
        occ = z < np.minimum(lo, tip.astype(np.float32)[:, None, None])  # between the jaws, nearer than tips
        row_hit = occ.any(axis=2)  # (M, K)
        first = np.argmax(occ, axis=2)  # first occupied step per pad row, from jaw 1
        last = (len(s) - 1) - np.argmax(occ[:, :, ::-1], axis=2)
        s_first = np.where(row_hit, s[first], np.inf)
        s_last = np.where(row_hit, s[last], -np.inf)
        return tip, occ, row_hit, first, last, s_first, s_last

    # Close around the guess, then centre the gripper between where the jaws stopped and check again:
    # the reported grasp is the centred gripper, so its fingers are the ones checked for collisions.
    *_, s_first, s_last = close(np.zeros(n), slice(MID, MID + 1))  # the pads' centre rows suffice
    lo, hi = s_first.min(axis=1), s_last.max(axis=1)
    hit = np.isfinite(lo)
    shift = np.where(hit, 0.5 * (np.where(hit, lo, 0) + np.where(hit, hi, 0)), 0.0)
    centred = np.abs(shift) <= shift_max
    shift = np.where(centred, shift, 0.0)
    tip, occ, row_hit, first, last, s_first, s_last = close(shift)
    s1, s2 = s_first.min(axis=1), s_last.max(axis=1)  # where the jaws stop
    touch1 = row_hit & (s_first <= s1[:, None] + 1)
    touch2 = row_hit & (s_last >= s2[:, None] - 1)
    k1, k2 = pick_rows(touch1, touch2)

    m = np.arange(n)
    i1, i2 = first[m, k1], last[m, k2]
    f1, f2 = flat[m, k1, i1], flat[m, k2, i2]  # the contact pixels (flat crop index)
    t1, t2 = off[m, k1], off[m, k2]
    p1u = cu + (s[i1] - 0.5) * au - t1 * av
    p1v = cv_ + (s[i1] - 0.5) * av + t1 * au
    p2u = cu + (s[i2] + 0.5) * au - t2 * av
    p2v = cv_ + (s[i2] + 0.5) * av + t2 * au
    zflat = view.z.ravel()
    z1, z2 = np.minimum(zflat[f1], tip), np.minimum(zflat[f2], tip)

    # Width at the contacts' depth, from the back-projected contacts.
    x1u, x1v = (p1u - view.cx) * z1 / fx, (p1v - view.cy) * z1 / fy
    x2u, x2v = (p2u - view.cx) * z2 / fx, (p2v - view.cy) * z2 / fy
    ex, ey = au / fx, av / fy  # the closing direction in the camera's xy plane
    el = np.sqrt(ex * ex + ey * ey)
    width = np.abs((x2u - x1u) * ex + (x2v - x1v) * ey) / el  # the jaw opening at the contacts

    # Force closure: outward normals (metric image-plane depth gradients) against the contact line.
    gu, gv = view.gu.ravel(), view.gv.ravel()
    n1u, n1v, n2u, n2v = gu[f1] * fx, gv[f1] * fy, gu[f2] * fx, gv[f2] * fy
    eu, ev = (p2u - p1u) / fx, (p2v - p1v) / fy
    el = np.sqrt(eu * eu + ev * ev) + 1e-15
    c1 = -(n1u * eu + n1v * ev) / ((np.sqrt(n1u * n1u + n1v * n1v) + 1e-15) * el)
    c2 = (n2u * eu + n2v * ev) / ((np.sqrt(n2u * n2u + n2v * n2v) + 1e-15) * el)
    c = np.minimum(c1, c2)
    mu = np.where(c > 1e-9, np.sqrt(np.maximum(1.0 - c * c, 0.0)) / np.maximum(c, 1e-9), np.inf)

    gu_c, gv_c = cu + shift * au, cv_ + shift * av  # the grasp centre: the centred gripper's
    pu_mid = (gu_c + 0.5).astype(np.intp)
    pv_mid = (gv_c + 0.5).astype(np.intp)
    near = view.near_mask.ravel()
    on_part = near[f1] & near[f2] & view.mask[np.clip(pv_mid, 0, h - 1), np.clip(pu_mid, 0, w - 1)]

    # Depth support: the share of each pad touching the part, times the valid share between the jaws.
    between = (s >= s1[:, None]) & (s <= s2[:, None])  # (M, S)
    valid = view.valid.ravel()[flat[:, MID, :]] & between
    support = (touch1.mean(axis=1) + touch2.mean(axis=1)) * 0.5 * valid.sum(1) / np.maximum(between.sum(1), 1)

    checks = (
        ("the jaws stop off-centre by more than 15 % of the opening", centred),
        ("no room for the fingers above the surface under them", (tip - z_top) >= opts.min_depth_offset),
        ("the jaws close on nothing", row_hit.any(axis=1)),
        ("a contact or the centre falls outside the part mask", on_part),
        ("the part is wider than the gripper opening", width <= opts.gripper_width * (1 + 1e-6)),
        (f"not force-closure at friction_coef {opts.friction_coef}", mu <= opts.friction_coef),
    )
    keep = checks[0][1] & checks[1][1] & checks[2][1] & checks[3][1] & checks[4][1] & checks[5][1]
    rejected: Counter = Counter()
    if not keep.any():  # the reason is only needed when nothing survives
        alive = np.ones(n, dtype=bool)
        for why, ok in checks:
            rejected[why] += int((alive & ~ok).sum())
            alive &= ok
    idx = np.flatnonzero(keep)
    return Closed(
        np.stack([p1u[idx], p1v[idx]], axis=1),
        np.stack([p2u[idx], p2v[idx]], axis=1),
        z1[idx],
        z2[idx],
        z_top[idx],
        tip[idx],
        mu[idx],
        support[idx],
        np.stack([au[idx], av[idx]], axis=1),
        np.stack([gu_c[idx], gv_c[idx]], axis=1),
        idx,
        rejected,
    )
