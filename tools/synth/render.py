"""Render a tool on a table with open3d ray casting (CPU, no display): RGB, z-depth, per-pixel label.

One ray per pixel through `o3d.t.geometry.RaycastingScene`. The hit geometry id gives the label (the table
and empty space are 0), the hit distance gives z-depth (the camera's rays have unit camera-frame z), and
the face normal gives Lambert + Blinn shading with one directional light and a cast shadow.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import open3d as o3d

from tools.synth.camera import Camera
from tools.synth.mesh import Mesh
from tools.synth.shapes import Part


@dataclass(frozen=True)
class Table:
    """A rectangular table top at z = 0 with a procedural wood / laminate texture."""

    size: tuple[float, float]  # metres along its own x, y
    center: tuple[float, float]
    yaw: float
    color: tuple[float, float, float]
    grain_freq: float  # stripes per metre; 0 = plain
    grain_angle: float
    grain_strength: float

    def mesh(self) -> Mesh:
        sx, sy = self.size[0] / 2, self.size[1] / 2
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        corners = np.array([[-sx, -sy], [sx, -sy], [sx, sy], [-sx, sy]]) @ np.array([[c, s], [-s, c]])
        corners += np.asarray(self.center)
        v = np.column_stack([corners, np.zeros(4)])
        return Mesh(v, np.array([[0, 1, 2], [0, 2, 3]]))

    def albedo(self, xy: np.ndarray) -> np.ndarray:
        """(N, 3) colour at table points (N, 2): grain stripes warped by low-frequency waves."""
        if self.grain_freq <= 0:
            return np.broadcast_to(np.asarray(self.color, np.float32), (len(xy), 3))
        c, s = np.float32(np.cos(self.grain_angle)), np.float32(np.sin(self.grain_angle))
        u = xy[:, 0] * c + xy[:, 1] * s
        v = -xy[:, 0] * s + xy[:, 1] * c
        warp = np.float32(0.004) * np.sin(v * np.float32(23.0))
        k = np.float32(1.0) + np.float32(self.grain_strength) * np.sin(
            np.float32(2 * np.pi * self.grain_freq) * (u + warp))
        return np.asarray(self.color, np.float32)[None, :] * k[:, None]


@dataclass(frozen=True)
class Light:
    direction: tuple[float, float, float]  # unit vector towards the light
    ambient: float = 0.35
    diffuse: float = 0.65


@dataclass(frozen=True)
class Rendered:
    rgb: np.ndarray  # (H, W, 3) uint8
    depth_mm: np.ndarray  # (H, W) uint16, 0 = no reading
    label: np.ndarray  # (H, W) uint8 UMD affordance ids
    part_index: np.ndarray  # (H, W) int16: index into the parts list, -1 = table / nothing


BACKGROUND = np.array([0.22, 0.23, 0.25], dtype=np.float32)


def _kinect_sigma(z: np.ndarray) -> np.ndarray:
    """Axial depth noise (metres) of a Kinect-class sensor, after Nguyen et al. 2012."""
    return np.float32(0.0012) + np.float32(0.0019) * (z - np.float32(0.4)) ** 2


def render(parts: list[Part], table: Table, camera: Camera, light: Light, rng: np.random.Generator,
           depth_noise: bool = True, shadows: bool = True, rgb_noise: float = 2.0) -> Rendered:
    """Ray-cast one view. `rng` drives only the sensor noise (RGB and depth).

    All shading runs on whole float32 images (most pixels hit the table anyway), masked at the end.
    """
    scene = o3d.t.geometry.RaycastingScene()
    for m in [table.mesh()] + [p.mesh for p in parts]:
        scene.add_triangles(o3d.core.Tensor(m.vertices.astype(np.float32)),
                            o3d.core.Tensor(m.triangles.astype(np.uint32)))
    h, w = camera.height, camera.width
    rays = camera.rays().reshape(-1, 6)
    out = scene.cast_rays(o3d.core.Tensor(rays))
    t = out["t_hit"].numpy()
    hit = np.isfinite(t)
    # geometry ids follow insertion order: 0 = table, 1.. = parts; a miss becomes -1
    gid = np.where(hit, out["geometry_ids"].numpy().astype(np.int32), -1)
    label_lut = np.array([0] + [p.label for p in parts] + [0], dtype=np.uint8)  # index -1 -> 0
    label = label_lut[gid]
    part_index = (gid - 1).clip(-1, None).astype(np.int16)

    tz = np.where(hit, t, 0.0).astype(np.float32)
    d = rays[:, 3:]
    n = out["primitive_normals"].numpy()  # unit length (0 on a miss)
    facing = np.where(np.einsum("ij,ij->i", n, d) > 0, np.float32(-1.0), np.float32(1.0))  # two-sided

    colors = np.array([(0.0, 0.0, 0.0)] + [p.color for p in parts] + [(0.0, 0.0, 0.0)], dtype=np.float32)
    albedo = colors[gid]
    table_idx = np.flatnonzero(gid == 0)
    table_xy = rays[table_idx, :2] + d[table_idx, :2] * tz[table_idx, None]
    albedo[table_idx] = table.albedo(table_xy)

    ldir = np.asarray(light.direction, np.float32)
    lam = np.clip((n @ ldir) * facing, 0.0, None)
    if shadows:
        lam *= _lit(parts, rays, tz, n * facing[:, None], ldir, gid, table_idx, table_xy, lam)
    col = albedo * (light.ambient + light.diffuse * lam)[:, None]
    shiny = np.array([0.0] + [p.specular for p in parts] + [0.0], dtype=np.float32)[gid]
    si = np.flatnonzero((shiny > 0) & (lam > 0))
    if len(si):  # Blinn highlight on the (few) metal pixels only
        view = -d[si] / np.linalg.norm(d[si], axis=1, keepdims=True)
        half = view + ldir
        half /= np.linalg.norm(half, axis=1, keepdims=True)
        cos_h = np.clip(np.einsum("ij,ij->i", n[si] * facing[si, None], half), 0.0, None)
        col[si] += (shiny[si] * cos_h**40)[:, None]
    col[~hit] = _background(h, w)[~hit]

    img = col.reshape(h, w, 3) * np.float32(255.0)
    img += rng.standard_normal((h, w, 1), dtype=np.float32) * np.float32(rgb_noise)  # luminance noise
    rgb = np.clip(np.rint(img), 0, 255).astype(np.uint8)

    z = tz
    if depth_noise:
        z = z + rng.standard_normal(z.shape, dtype=np.float32) * _kinect_sigma(z)
    depth_mm = np.where(hit, np.clip(np.rint(z * 1000.0), 1, 65535), 0).astype(np.uint16)
    return Rendered(rgb, depth_mm.reshape(h, w), label.reshape(h, w), part_index.reshape(h, w))


def _lit(parts: list[Part], rays: np.ndarray, tz: np.ndarray, n: np.ndarray, ldir: np.ndarray,
         gid: np.ndarray, table_idx: np.ndarray, table_xy: np.ndarray, lam: np.ndarray) -> np.ndarray:
    """1 where the light reaches the surface, 0 in shadow.

    Only the tool casts shadows (the table is one plane), so shadow rays are cast from tool pixels and from
    the table pixels inside the tool's shadow footprint: the tool's bounding box swept along the light down
    to z = 0. That is a few percent of the image instead of all of it.
    """
    lit = np.ones(len(tz), np.float32)
    if not parts or ldir[2] <= 1e-3:
        return lit
    verts = np.concatenate([p.mesh.vertices for p in parts])
    lo, hi = verts.min(axis=0), verts.max(axis=0)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    foot = np.concatenate([corners[:, :2], corners[:, :2] - corners[:, 2:3] / ldir[2] * ldir[None, :2]])
    flo, fhi = foot.min(axis=0) - 0.005, foot.max(axis=0) + 0.005
    inside = np.all((table_xy >= flo) & (table_xy <= fhi), axis=1)
    cand = np.concatenate([table_idx[inside], np.flatnonzero(gid > 0)])
    cand = cand[lam[cand] > 0]
    if len(cand) == 0:
        return lit
    scene = o3d.t.geometry.RaycastingScene()
    for p in parts:
        scene.add_triangles(o3d.core.Tensor(p.mesh.vertices.astype(np.float32)),
                            o3d.core.Tensor(p.mesh.triangles.astype(np.uint32)))
    srays = np.empty((len(cand), 6), np.float32)
    srays[:, :3] = rays[cand, :3] + rays[cand, 3:] * tz[cand, None] + n[cand] * np.float32(5e-4)
    srays[:, 3:] = ldir
    lit[cand] = ~scene.test_occlusions(o3d.core.Tensor(srays), tnear=1e-4).numpy()
    return lit


@lru_cache(maxsize=4)
def _background(h: int, w: int) -> np.ndarray:
    """(H*W, 3) dim vertical gradient where no surface was hit."""
    ramp = (0.8 + 0.4 * np.linspace(0, 1, h, dtype=np.float32)).repeat(w)
    bg = (BACKGROUND[None, :] * ramp[:, None]).astype(np.float32)
    bg.setflags(write=False)
    return bg
