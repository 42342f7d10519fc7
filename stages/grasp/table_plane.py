"""The world frame of the top-down picks: configured extrinsics, else the table plane, else the camera.

- `extrinsics`: world_from_camera as configured.
- `table_plane`: a plane fitted with open3d's RANSAC (`segment_plane`) to the back-projected depth.
  World z is the plane normal pointing towards the camera, the origin is the plane point nearest the
  camera, world x is the camera's x axis projected onto the plane.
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


def fit_table_plane(
    depth: np.ndarray, intrinsics: tuple[float, ...], threshold: float, iterations: int, seed: int
) -> np.ndarray | None:
    """world_from_camera from the dominant plane in the depth (whole image, so that every task of an
    image gets the same frame), or None when there are too few points or inliers."""
    import open3d as o3d

    stride = max(1, int(np.ceil(np.sqrt(depth.size / MAX_POINTS))))
    pts = backproject(depth, intrinsics, stride)
    if len(pts) < 500:
        return None
    o3d.utility.random.seed(int(seed))
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    model, inliers = cloud.segment_plane(threshold, 3, iterations)
    if len(inliers) < max(300, 0.15 * len(pts)):
        return None
    return frame_from_plane(np.asarray(model[:3]), float(model[3]))


def part_on_plane(
    world: np.ndarray, depth: np.ndarray, intrinsics: tuple[float, ...], mask: np.ndarray, tol: float
) -> bool:
    """The part lies on the camera's side of the plane (else the plane is not what it rests on).
    `depth` and `mask` may be a crop, with the intrinsics' principal point shifted to match."""
    pts = backproject(np.where(mask, depth, 0), intrinsics)
    if len(pts) == 0:
        return False
    return bool(np.median(pts @ world[2, :3] + world[2, 3]) >= -tol)
