"""Pinhole camera at UMD's intrinsics and the rays it casts (OpenCV convention: x right, y down, z ahead)."""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import open3d as o3d

from schemas.vocab import UMD_INTRINSICS, UMD_SIZE


@dataclass(frozen=True)
class Camera:
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    world_to_cam: np.ndarray  # 4x4

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def position(self) -> np.ndarray:
        r, t = self.world_to_cam[:3, :3], self.world_to_cam[:3, 3]
        return -r.T @ t

    def rays(self) -> np.ndarray:
        """(H, W, 6) float32 origin + direction per pixel, world frame.

        Directions have camera-frame z = 1, so a hit distance t *is* the z-depth. Pixel centres sit at integer
        coordinates, as in UMD's (u - cx) / f back-projection; open3d's pinhole puts them at u + 0.5, hence
        the half-pixel shift of the centre handed to it (`camera_dirs` is the same maths in numpy).
        """
        k = self.K
        k[0, 2] += 0.5
        k[1, 2] += 0.5
        rays = o3d.t.geometry.RaycastingScene.create_rays_pinhole(
            o3d.core.Tensor(k), o3d.core.Tensor(self.world_to_cam), self.width, self.height)
        return rays.numpy()


@lru_cache(maxsize=4)
def camera_dirs(fx: float, fy: float, cx: float, cy: float, width: int, height: int) -> np.ndarray:
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    d = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], axis=-1).astype(np.float32)
    d.setflags(write=False)
    return d


def look_at(eye, target, roll: float = 0.0, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """World-to-camera 4x4 for a camera at `eye` looking at `target`, rolled by `roll` radians."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, float))
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("look_at: viewing direction is parallel to the up vector")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = np.cos(roll), np.sin(roll)
    x, y = c * x + s * y, -s * x + c * y
    r = np.stack([x, y, z])
    m = np.eye(4)
    m[:3, :3] = r
    m[:3, 3] = -r @ eye
    return m


def umd_camera(world_to_cam: np.ndarray) -> Camera:
    """A camera with UMD's intrinsics (fx = fy = 570.3, cx = 319.5, cy = 239.5, 640x480)."""
    fx, fy, cx, cy = UMD_INTRINSICS
    h, w = UMD_SIZE
    return Camera(fx, fy, cx, cy, w, h, np.asarray(world_to_cam, float))
