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
        """(N, 3) float32 colour at table points (N, 2): grain stripes warped by a low-frequency wave."""
        color = np.asarray(self.color, np.float32)
        if self.grain_freq <= 0:
            return np.repeat(color[None, :], len(xy), axis=0)
        c, s = np.float32(np.cos(self.grain_angle)), np.float32(np.sin(self.grain_angle))
        u = xy[:, 0] * c + xy[:, 1] * s
        v = xy[:, 1] * c - xy[:, 0] * s
        u += np.float32(0.004) * np.sin(v * np.float32(23.0))
        k = np.sin(u * np.float32(2 * np.pi * self.grain_freq))
        k *= np.float32(self.grain_strength)
        k += np.float32(1.0)
        return k[:, None] * color[None, :]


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
           depth_noise: bool = True, shadows: bool = True, rgb_noise: float = 2.0, nthreads: int = 0) -> Rendered:
    """Ray-cast one view. `rng` drives only the sensor noise (RGB and depth); `nthreads` 0 = all cores.

    The table is a plane with a known normal, so its pixels are shaded with whole-image vector maths; the
    generic normal-based path runs only on the (few) tool pixels.
    """
    scene = o3d.t.geometry.RaycastingScene()
    for m in [table.mesh()] + [p.mesh for p in parts]:
        scene.add_triangles(o3d.core.Tensor(m.vertices.astype(np.float32)),
                            o3d.core.Tensor(m.triangles.astype(np.uint32)))
    h, w = camera.height, camera.width
    rays = camera.rays().reshape(-1, 6)
    out = scene.cast_rays(o3d.core.Tensor(rays), nthreads=nthreads)
    t = out["t_hit"].numpy()
    hit = np.isfinite(t)
    # geometry ids follow insertion order: 0 = table, 1.. = parts; a miss becomes -1
    gid = np.where(hit, out["geometry_ids"].numpy().astype(np.int32), -1)
    label_lut = np.array([0] + [p.label for p in parts] + [0], dtype=np.uint8)  # index -1 -> 0
    label = label_lut[gid]
    part_index = (gid - 1).clip(-1, None).astype(np.int16)
    tz = np.where(hit, t, np.float32(0.0))
    d = rays[:, 3:]
    xy = rays[:, :2] + d[:, :2] * tz[:, None]

    ldir = np.asarray(light.direction, np.float32)
    # table (and, for now, every) pixel: normal +z
    albedo = table.albedo(xy)
    lam = np.full(h * w, max(float(ldir[2]), 0.0), np.float32)
    # tool pixels: their own colour and normal, shaded two-sided (normals turned towards the camera)
    ti = np.flatnonzero(gid > 0)
    g = gid[ti]
    n = out["primitive_normals"].numpy()[ti]  # unit length
    n *= np.where(np.einsum("ij,ij->i", n, d[ti]) > 0, np.float32(-1.0), np.float32(1.0))[:, None]
    albedo[ti] = np.array([(0.0, 0.0, 0.0)] + [p.color for p in parts], np.float32)[g]
    lam[ti] = np.clip(n @ ldir, 0.0, None)
    if shadows and parts:
        _shadow(scene, parts, rays, tz, xy, gid, ti, n, ldir, lam)
    col = albedo * (np.float32(light.ambient) + np.float32(light.diffuse) * lam)[:, None]
    shiny = np.array([0.0] + [p.specular for p in parts], np.float32)[g]
    si = np.flatnonzero((shiny > 0) & (lam[ti] > 0))
    if len(si):  # Blinn highlight on lit metal pixels
        view = -d[ti[si]] / np.linalg.norm(d[ti[si]], axis=1, keepdims=True)
        half = view + ldir
        half /= np.linalg.norm(half, axis=1, keepdims=True)
        cos_h = np.clip(np.einsum("ij,ij->i", n[si], half), 0.0, None)
        col[ti[si]] += (shiny[si] * cos_h**40)[:, None]
    np.copyto(col, _background(h, w), where=~hit[:, None])

    img = col.reshape(h, w, 3) * np.float32(255.0)
    img += (_noise(rng, h * w) * np.float32(rgb_noise)).reshape(h, w, 1)  # luminance noise
    rgb = np.clip(img + np.float32(0.5), 0, 255).astype(np.uint8)

    z = tz
    if depth_noise:
        z = z + _noise(rng, h * w) * _kinect_sigma(z)
    depth_mm = (np.clip(z, 0.001, 65.535) * np.float32(1000.0) + np.float32(0.5)).astype(np.uint16)
    depth_mm[~hit] = 0
    return Rendered(rgb, depth_mm.reshape(h, w), label.reshape(h, w), part_index.reshape(h, w))


def _shadow(scene, parts: list[Part], rays: np.ndarray, tz: np.ndarray, xy: np.ndarray, gid: np.ndarray,
            ti: np.ndarray, n_tool: np.ndarray, ldir: np.ndarray, lam: np.ndarray) -> None:
    """Zero `lam` where the light is blocked.

    Only the tool casts shadows (light comes from above, the table is one plane), so shadow rays go only
    from lit tool pixels and from table pixels inside the tool's shadow footprint: the tool's bounding box
    swept along the light down to z = 0. That is a few percent of the image instead of all of it.
    """
    if ldir[2] <= 1e-3:
        return
    verts = np.concatenate([p.mesh.vertices for p in parts])
    lo, hi = verts.min(axis=0), verts.max(axis=0)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    foot = np.concatenate([corners[:, :2], corners[:, :2] - corners[:, 2:3] / ldir[2] * ldir[None, :2]])
    flo, fhi = foot.min(axis=0) - 0.005, foot.max(axis=0) + 0.005
    inside = (xy[:, 0] >= flo[0]) & (xy[:, 0] <= fhi[0]) & (xy[:, 1] >= flo[1]) & (xy[:, 1] <= fhi[1])
    table_c = np.flatnonzero(inside & (gid == 0))
    tool_c = np.flatnonzero(lam[ti] > 0)
    cand = np.concatenate([table_c, ti[tool_c]])
    if len(cand) == 0:
        return
    normals = np.concatenate([np.broadcast_to(np.float32([0, 0, 1]), (len(table_c), 3)), n_tool[tool_c]])
    srays = np.empty((len(cand), 6), np.float32)
    srays[:, :3] = rays[cand, :3] + rays[cand, 3:] * tz[cand, None] + normals * np.float32(5e-4)
    srays[:, 3:] = ldir
    blocked = scene.test_occlusions(o3d.core.Tensor(srays), tnear=1e-4).numpy()
    lam[cand[blocked]] = 0.0


_NOISE_BANK_SIZE = 1 << 21


@lru_cache(maxsize=1)
def _noise_bank() -> np.ndarray:
    bank = np.random.default_rng(20150526).standard_normal(_NOISE_BANK_SIZE, dtype=np.float32)
    bank.setflags(write=False)
    return bank


def _noise(rng: np.random.Generator, n: int) -> np.ndarray:
    """n standard-normal floats: a window of a fixed bank at an `rng`-chosen offset (cheap, reproducible)."""
    start = int(rng.integers(0, _NOISE_BANK_SIZE - n))
    return _noise_bank()[start : start + n]


@lru_cache(maxsize=4)
def _background(h: int, w: int) -> np.ndarray:
    """(H*W, 3) dim vertical gradient where no surface was hit."""
    ramp = (0.8 + 0.4 * np.linspace(0, 1, h, dtype=np.float32)).repeat(w)
    bg = (BACKGROUND[None, :] * ramp[:, None]).astype(np.float32)
    bg.setflags(write=False)
    return bg
