"""Grasp depth, finger collision and jaw closing for many candidate axes at once.

For each candidate (a centre and a closing axis in the image) the two fingers are modelled as boxes of
finger_width x finger_height (m) seen from the camera. The fingertip depth is `depth_offset` below the
top of the part, raised until the open fingers clear the nearest surface under their footprints by
`clearance`. The jaws then close along the axis over the depth image: a jaw stops at the first pixel
under its pad that is nearer than the fingertips. Those pixels are the contacts; their depth-gradient
normals give the smallest friction coefficient at which the pair is force-closure.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

import cv2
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
    rejected: Counter  # why the other candidates were dropped

    def __len__(self) -> int:
        return len(self.tip)


def focal_along(du: np.ndarray, dv: np.ndarray, fx: float, fy: float) -> np.ndarray:
    """Pixels per (metre / depth) along the unit pixel direction (du, dv)."""
    return 1.0 / np.sqrt((du / fx) ** 2 + (dv / fy) ** 2)


def min_friction(
    view: DepthView, q1: np.ndarray, q2: np.ndarray, p1: np.ndarray, p2: np.ndarray
) -> np.ndarray:
    """tan of the larger angle between each contact's outward normal and the line between the contacts,
    computed in metric image-plane coordinates (inf where a normal is undefined or faces inward)."""
    fx, fy = view.fx, view.fy
    n1 = np.stack([view.gu[q1[:, 1], q1[:, 0]] * fx, view.gv[q1[:, 1], q1[:, 0]] * fy], 1)
    n2 = np.stack([view.gu[q2[:, 1], q2[:, 0]] * fx, view.gv[q2[:, 1], q2[:, 0]] * fy], 1)
    e = np.stack([(p2[:, 0] - p1[:, 0]) / fx, (p2[:, 1] - p1[:, 1]) / fy], 1)
    e /= np.maximum(np.linalg.norm(e, axis=1, keepdims=True), 1e-15)
    l1, l2 = np.linalg.norm(n1, axis=1), np.linalg.norm(n2, axis=1)
    c1 = -(n1 * e).sum(1) / np.maximum(l1, 1e-15)
    c2 = (n2 * e).sum(1) / np.maximum(l2, 1e-15)
    c = np.clip(np.minimum(c1, c2), -1.0, 1.0)
    mu = np.tan(np.arccos(c))
    return np.where((c > 1e-9) & (l1 > 1e-12) & (l2 > 1e-12), mu, np.inf)


def _pick_rows(touch1: np.ndarray, touch2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pad rows (M,) for the two contacts: a row both pads touch (nearest the pad centre) when there is
    one, so that the contact line runs along the closing axis; else the touching rows closest together."""
    k = touch1.shape[1]
    kdist = np.abs(np.arange(k) - (k - 1) / 2.0)
    pair_cost = np.abs(np.arange(k)[:, None] - np.arange(k)[None, :]) * 10.0 + kdist[:, None] + kdist[None, :]
    cost = np.where(touch1[:, :, None] & touch2[:, None, :], pair_cost[None], np.inf).reshape(len(touch1), -1)
    best = np.argmin(cost, axis=1)
    return best // k, best % k


def close_jaws(view: DepthView, a_pts: np.ndarray, b_pts: np.ndarray, opts: AntipodalOptions) -> Closed:
    """Close the jaws on every candidate axis from contact guess a_pts (jaw 1 side) to b_pts (jaw 2).
    Fingers reaching beyond the image meet its zero-depth padding and fail the room check."""
    h, w = view.z.shape
    rejected: Counter = Counter()
    m_all = len(a_pts)
    axis = b_pts - a_pts
    axis /= np.maximum(np.linalg.norm(axis, axis=1, keepdims=True), 1e-12)
    perp = np.stack([-axis[:, 1], axis[:, 0]], 1)
    c0 = 0.5 * (a_pts + b_pts)
    zflat = view.z.ravel()

    # The top of the part along the guessed contact segment.
    frac = np.linspace(0.0, 1.0, 9)
    seg = a_pts[:, None, :] + frac[None, :, None] * (b_pts - a_pts)[:, None, :]
    su = np.clip(np.rint(seg[..., 0]).astype(np.int64), 0, w - 1)
    sv = np.clip(np.rint(seg[..., 1]).astype(np.int64), 0, h - 1)
    z_top = view.z[sv, su].min(1).astype(np.float64)

    f_ax = focal_along(axis[:, 0], axis[:, 1], view.fx, view.fy)
    f_pp = focal_along(perp[:, 0], perp[:, 1], view.fx, view.fy)
    z_px = np.maximum(z_top, view.z_near)  # keeps every sample inside the (padded) crop
    half = 0.5 * opts.gripper_width * f_ax / z_px
    fw = np.maximum(opts.finger_width * f_ax / z_px, 1.0)
    fh = opts.finger_height * f_pp / z_px
    smax = int(np.ceil((half + fw).max()))
    s = np.arange(-smax, smax + 1, dtype=np.float32)
    t = (np.linspace(-0.5, 0.5, PAD_SAMPLES)[None, :] * fh[:, None]).astype(np.float32)  # (M, K)

    # Sample positions (M, K, S): pad row k, position s along the axis. +0.5 then truncation rounds
    # (positions are >= 0 inside the padded crop).
    f32 = np.float32
    au, av = axis[:, 0].astype(f32)[:, None], axis[:, 1].astype(f32)[:, None]
    line_u = c0[:, 0].astype(f32)[:, None] + 0.5 + s[None, :] * au  # (M, S)
    line_v = c0[:, 1].astype(f32)[:, None] + 0.5 + s[None, :] * av
    off_u, off_v = t * perp[:, 0].astype(f32)[:, None], t * perp[:, 1].astype(f32)[:, None]  # (M, K)
    qu = (line_u[:, None, :] + off_u[:, :, None]).astype(np.int32)  # (M, K, S)
    qv = (line_v[:, None, :] + off_v[:, :, None]).astype(np.int32)
    flat = qv * w
    flat += qu
    np.clip(flat, 0, h * w - 1, out=flat)  # a no-op: the crop's margin covers the fingers' reach
    zq = zflat[flat]

    abs_s = np.abs(s)[None, :]
    extent = abs_s <= (half + fw)[:, None]  # (M, S)
    footprint = extent & (abs_s >= half[:, None])
    opening = abs_s < half[:, None]
    z_floor = np.where(footprint, zq.min(axis=1), np.inf).min(axis=1)
    tip = np.minimum(z_top + opts.depth_offset, z_floor - opts.clearance)
    room = (tip - z_top) >= opts.min_depth_offset

    # Occupancy counts only between the open jaws.
    occ = zq < tip.astype(f32)[:, None, None]
    occ &= opening[:, None, :]  # (M, K, S)
    row_hit = occ.any(2)  # (M, K)
    has = row_hit.any(1)
    n_s = len(s)
    first = np.argmax(occ, axis=2)  # (M, K) first occupied sample per pad row, from jaw 1
    last = n_s - 1 - np.argmax(occ[:, :, ::-1], axis=2)
    s_first = np.where(row_hit, s[first], np.inf)
    s_last = np.where(row_hit, s[last], -np.inf)
    s1 = s_first.min(1)  # where jaw 1 stops
    s2 = s_last.max(1)
    touch1 = row_hit & (s_first <= s1[:, None] + 1)
    touch2 = row_hit & (s_last >= s2[:, None] - 1)
    k1, k2 = _pick_rows(touch1, touch2)

    m = np.arange(m_all)
    i1, i2 = first[m, k1], last[m, k2]
    p1 = c0 + (s[i1] - 0.5)[:, None] * axis + t[m, k1][:, None] * perp
    p2 = c0 + (s[i2] + 0.5)[:, None] * axis + t[m, k2][:, None] * perp
    q1 = np.stack([qu[m, k1, i1], qv[m, k1, i1]], 1).astype(np.int64)
    q2 = np.stack([qu[m, k2, i2], qv[m, k2, i2]], 1).astype(np.int64)
    z1 = np.minimum(view.z[q1[:, 1], q1[:, 0]], tip)
    z2 = np.minimum(view.z[q2[:, 1], q2[:, 0]], tip)

    # Width at the contacts' depth, from the back-projected contacts.
    x1 = np.stack([(p1[:, 0] - view.cx) * z1 / view.fx, (p1[:, 1] - view.cy) * z1 / view.fy, z1], 1)
    x2 = np.stack([(p2[:, 0] - view.cx) * z2 / view.fx, (p2[:, 1] - view.cy) * z2 / view.fy, z2], 1)
    width = np.linalg.norm(x1 - x2, axis=1)

    near_mask = cv2.dilate(view.mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    centre = 0.5 * (p1 + p2)
    cu = np.clip(np.rint(centre[:, 0]).astype(np.int64), 0, w - 1)
    cv_ = np.clip(np.rint(centre[:, 1]).astype(np.int64), 0, h - 1)
    on_part = near_mask[q1[:, 1], q1[:, 0]] & near_mask[q2[:, 1], q2[:, 0]] & view.mask[cv_, cu]

    mu = min_friction(view, q1, q2, p1, p2)

    # Depth support: the share of each pad touching the part, times the valid-reading share between.
    between = (s[None, :] >= s1[:, None]) & (s[None, :] <= s2[:, None])  # (M, S)
    valid = view.valid.ravel()[flat[:, PAD_SAMPLES // 2, :]] & between  # along the pad's centre row
    valid_frac = valid.sum(1) / np.maximum(between.sum(1), 1)
    support = 0.5 * (touch1.mean(1) + touch2.mean(1)) * valid_frac

    steps = [
        ("no room for the fingers above the surface under them", room),
        ("the jaws close on nothing", has),
        ("a contact or the centre falls outside the part mask", on_part),
        ("the part is wider than the gripper opening", width <= opts.gripper_width * (1 + 1e-6)),
        (f"not force-closure at friction_coef {opts.friction_coef}", mu <= opts.friction_coef),
    ]
    keep = np.ones(m_all, dtype=bool)
    for why, ok in steps:
        rejected[why] += int((keep & ~ok).sum())
        keep &= ok
    return Closed(
        p1[keep], p2[keep], z1[keep], z2[keep], z_top[keep], tip[keep], mu[keep], support[keep], rejected
    )
