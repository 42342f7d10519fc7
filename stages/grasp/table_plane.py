"""The world frame of the top-down picks: configured extrinsics, else the table plane, else the camera.

- `extrinsics`: world_from_camera as configured.
- `table_plane`: a plane fitted by RANSAC to the back-projected depth, then refitted by least squares to
  its inliers. World z is the plane normal pointing towards the camera, the origin is the plane point
  nearest the camera, world x is the camera's x axis projected onto the plane.

The RANSAC is our own, seeded and free of thread-count effects: open3d's `segment_plane` runs its
hypotheses on OpenMP threads, so the same depth gave planes differing by ~1e-4 between processes with
other thread counts (and so records that differ between two runs of one manifest). Every sum here is an
elementwise numpy expression or an einsum (no BLAS), so a run's frames are the same on every rerun.
- `camera`: no plane could be fitted; the camera is taken to look straight down (world = camera rotated
  180 deg about x, so that the camera's viewing direction is world -z).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

CAMERA_DOWN = np.diag([1.0, -1.0, -1.0, 1.0])  # world_from_camera when nothing better is known
MAX_POINTS = 3_000


@dataclass(frozen=True)
class WorldFrame:
    frame: str  # extrinsics | table_plane | camera
    world_from_camera: np.ndarray  # 4x4 float64


def backproject(depth: np.ndarray, intrinsics: tuple[float, ...], stride: int = 1) -> np.ndarray:
    """Valid pixels of every `stride`-th row and column to (N, 3) camera points (m)."""
    fx, fy, cx, cy = intrinsics
    sub = depth[::stride, ::stride].astype(np.float64)
    vv, uu = np.mgrid[0 : depth.shape[0] : stride, 0 : depth.shape[1] : stride]
    ok = np.isfinite(sub) & (sub > 0)
    z, u, v = sub[ok], uu[ok], vv[ok]
    return np.stack([(u - cx) * z / fx, (v - cy) * z / fy, z], axis=1)


def frame_from_plane(normal: np.ndarray, offset: float) -> np.ndarray:
    """world_from_camera for the plane normal . x + offset = 0 (camera coordinates)."""
    n = np.asarray(normal, dtype=np.float64)
    length = np.linalg.norm(n)
    n, offset = n / length, offset / length
    if offset < 0:  # make the normal point towards the camera (the origin is on the positive side)
        n, offset = -n, -offset
    origin = -offset * n
    x = np.array([1.0, 0.0, 0.0]) - n[0] * n
    if np.linalg.norm(x) < 1e-6:
        x = np.array([0.0, 1.0, 0.0]) - n[1] * n
    x /= np.linalg.norm(x)
    y = np.cross(n, x)
    rot = np.stack([x, y, n])  # rows: world axes in camera coordinates
    out = np.eye(4)
    out[:3, :3] = rot
    out[:3, 3] = -rot @ origin
    return out


def _plane_distances(pts: np.ndarray, normals: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """|n . p + d| for every (plane, point): (H, N). einsum, not a BLAS matmul, so that the result does
    not depend on how many threads a BLAS uses."""
    return np.abs(np.einsum("hk,nk->hn", normals, pts) + offsets[:, None])


def ransac_plane(
    pts: np.ndarray, threshold: float, iterations: int, seed: int, chunk: int = 128
) -> tuple[np.ndarray, float, np.ndarray] | None:
    """(unit normal, offset, inlier mask) of the plane n . p + d = 0 with the most points within
    `threshold` among `iterations` seeded 3-point hypotheses, refitted to its inliers by least squares;
    None when every hypothesis is degenerate. Deterministic for given points and seed."""
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(pts), size=(iterations, 3))
    a, b, c = pts[idx[:, 0]], pts[idx[:, 1]], pts[idx[:, 2]]
    normals = np.cross(b - a, c - a)
    length = np.sqrt(np.einsum("hk,hk->h", normals, normals))
    ok = length > 1e-12
    if not ok.any():
        return None
    normals, a = normals[ok] / length[ok, None], a[ok]
    offsets = -np.einsum("hk,hk->h", normals, a)
    counts = np.concatenate([
        (_plane_distances(pts, normals[i : i + chunk], offsets[i : i + chunk]) <= threshold).sum(axis=1)
        for i in range(0, len(normals), chunk)  # bounded memory for many iterations
    ])
    best = int(np.argmax(counts))  # the first of equals
    inliers = _plane_distances(pts, normals[best : best + 1], offsets[best : best + 1])[0] <= threshold
    centre = pts[inliers].mean(axis=0)
    centred = pts[inliers] - centre
    _, vecs = np.linalg.eigh(np.einsum("nk,nl->kl", centred, centred))
    normal = vecs[:, 0]  # the direction of least spread
    offset = -float(np.einsum("k,k->", normal, centre))
    refit = _plane_distances(pts, normal[None, :], np.array([offset]))[0] <= threshold
    if refit.sum() >= inliers.sum():
        inliers = refit
    else:  # the least-squares plane lost points (a second surface pulled it): keep the RANSAC plane
        normal, offset = normals[best], float(offsets[best])
    return normal, offset, inliers


def fit_table_plane(
    depth: np.ndarray, intrinsics: tuple[float, ...], threshold: float, iterations: int, seed: int
) -> np.ndarray | None:
    """world_from_camera from the dominant plane in the depth (whole image, so that every task of an
    image gets the same frame), or None when there are too few points or inliers."""
    stride = max(1, int(np.ceil(np.sqrt(depth.size / MAX_POINTS))))
    pts = backproject(depth, intrinsics, stride)
    if len(pts) < 500:
        return None
    found = ransac_plane(pts, threshold, iterations, seed)
    if found is None:
        return None
    normal, offset, inliers = found
    if int(inliers.sum()) < max(300, 0.15 * len(pts)):
        return None
    return frame_from_plane(normal, offset)


def part_on_plane(
    world: np.ndarray, depth: np.ndarray, intrinsics: tuple[float, ...], mask: np.ndarray, tol: float
) -> bool:
    """The part lies on the camera's side of the plane (else the plane is not what it rests on).
    `depth` and `mask` may be a crop, with the intrinsics' principal point shifted to match."""
    pts = backproject(np.where(mask, depth, 0), intrinsics)
    if len(pts) == 0:
        return False
    return bool(np.median(pts @ world[2, :3] + world[2, 3]) >= -tol)
