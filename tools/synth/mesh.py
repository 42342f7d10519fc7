"""Tiny triangle-mesh primitives in numpy (metres), built for ray casting, not for display.

Everything is a `Mesh` (vertices Nx3 float64, triangles Mx3 int64). Surfaces of revolution (`lathe`)
cover containers, bowls, rods and tori; `extrude` covers flat blades and boxes. Triangle winding is not
relied on anywhere: the renderer shades both sides.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Mesh:
    vertices: np.ndarray  # (N, 3) float64
    triangles: np.ndarray  # (M, 3) int64

    def transformed(self, rotation: np.ndarray | None = None, translation=(0.0, 0.0, 0.0)) -> Mesh:
        """Rotate about the origin, then translate."""
        v = self.vertices if rotation is None else self.vertices @ np.asarray(rotation, float).T
        return Mesh(v + np.asarray(translation, float), self.triangles)

    def scaled(self, sx: float, sy: float, sz: float) -> Mesh:
        return Mesh(self.vertices * np.array([sx, sy, sz]), self.triangles)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self.vertices.min(axis=0), self.vertices.max(axis=0)


def merge(*meshes: Mesh) -> Mesh:
    """One mesh from several (indices re-based)."""
    verts, tris, base = [], [], 0
    for m in meshes:
        verts.append(m.vertices)
        tris.append(m.triangles + base)
        base += len(m.vertices)
    return Mesh(np.concatenate(verts), np.concatenate(tris))


def rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def lathe(profile, segments: int = 40, sweep: tuple[float, float] | None = None) -> Mesh:
    """Revolve a polyline of (r, z) points about the z axis.

    A point with r = 0 closes the surface there (its ring collapses to the axis). `sweep` = (a0, a1)
    revolves only over that angle range (an open surface), e.g. half a torus for a mug handle.
    """
    prof = np.asarray(profile, float)
    if prof.ndim != 2 or prof.shape[1] != 2 or len(prof) < 2:
        raise ValueError(f"lathe profile must be a list of >= 2 (r, z) points, got shape {prof.shape}")
    if sweep is None:
        theta = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
    else:
        theta = np.linspace(sweep[0], sweep[1], segments)
    c, s = np.cos(theta), np.sin(theta)
    r, z = prof[:, 0:1], prof[:, 1:2]
    verts = np.stack([r * c, r * s, np.broadcast_to(z, (len(prof), segments))], axis=-1).reshape(-1, 3)
    i = np.arange(len(prof) - 1)[:, None]
    j = np.arange(segments if sweep is None else segments - 1)[None, :]
    j1 = (j + 1) % segments
    a, b = i * segments + j, i * segments + j1
    cc, d = (i + 1) * segments + j, (i + 1) * segments + j1
    tris = np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3), np.stack([a, d, cc], -1).reshape(-1, 3)])
    return Mesh(verts, tris.astype(np.int64))


def arc(r0: float, z0: float, radius: float, a0: float, a1: float, n: int = 8) -> np.ndarray:
    """Points (r, z) on a circle of `radius` centred at (r0, z0), angles a0..a1 (radians, from +r)."""
    a = np.linspace(a0, a1, n)
    return np.stack([r0 + radius * np.cos(a), z0 + radius * np.sin(a)], axis=-1)


def cylinder(radius: float, length: float, segments: int = 24) -> Mesh:
    """Closed cylinder along +z from z = 0 to z = length."""
    return lathe([(0, 0), (radius, 0), (radius, length), (0, length)], segments)


def capsule(radius: float, length: float, segments: int = 24) -> Mesh:
    """Closed rod with rounded ends along +z, total length `length` from z = 0."""
    r = min(radius, length / 2)
    bottom = arc(0, r, r, -np.pi / 2, 0, 5)
    top = arc(0, length - r, r, 0, np.pi / 2, 5)
    return lathe(np.concatenate([bottom, top]), segments)


def torus(major: float, minor: float, segments: int = 32, tube_segments: int = 12,
          sweep: tuple[float, float] | None = None) -> Mesh:
    """Torus about the z axis, centred at the origin (a partial one with `sweep`)."""
    return lathe(arc(major, 0, minor, -np.pi, np.pi, tube_segments + 1), segments, sweep)


def rod_between(p0, p1, radius: float, rounded: bool = True, segments: int = 20) -> Mesh:
    """A cylinder (or capsule) whose axis runs from p0 to p1."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    axis = p1 - p0
    length = float(np.linalg.norm(axis))
    if length <= 0:
        raise ValueError("rod_between needs two distinct points")
    m = capsule(radius, length, segments) if rounded else cylinder(radius, length, segments)
    return m.transformed(_rotation_z_to(axis / length), p0)


def _rotation_z_to(d: np.ndarray) -> np.ndarray:
    """Rotation taking +z onto unit vector d (Rodrigues)."""
    z = np.array([0.0, 0.0, 1.0])
    v = np.cross(z, d)
    c = float(z @ d)
    if np.linalg.norm(v) < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx * (1.0 / (1.0 + c))


def extrude(polygon, z0: float, z1: float) -> Mesh:
    """Prism from a convex 2-D polygon (x, y points in order) between heights z0 and z1."""
    poly = np.asarray(polygon, float)
    n = len(poly)
    if poly.ndim != 2 or poly.shape[1] != 2 or n < 3:
        raise ValueError(f"extrude needs a polygon of >= 3 (x, y) points, got shape {poly.shape}")
    bottom = np.column_stack([poly, np.full(n, z0)])
    top = np.column_stack([poly, np.full(n, z1)])
    verts = np.concatenate([bottom, top])
    fan = [(0, k, k + 1) for k in range(1, n - 1)]
    caps = [t for t in fan] + [(n + a, n + c, n + b) for a, b, c in fan]
    sides = []
    for k in range(n):
        k1 = (k + 1) % n
        sides += [(k, k1, n + k1), (k, n + k1, n + k)]
    return Mesh(verts, np.asarray(caps + sides, np.int64))


def box(sx: float, sy: float, sz: float, center=(0.0, 0.0, 0.0)) -> Mesh:
    """Axis-aligned box of size (sx, sy, sz) around `center`."""
    cx, cy, cz = center
    rect = [(cx - sx / 2, cy - sy / 2), (cx + sx / 2, cy - sy / 2), (cx + sx / 2, cy + sy / 2),
            (cx - sx / 2, cy + sy / 2)]
    return extrude(rect, cz - sz / 2, cz + sz / 2)


def rounded_rect(sx: float, sy: float, corner: float, n: int = 4) -> np.ndarray:
    """A convex rounded rectangle outline centred at the origin."""
    c = min(corner, sx / 2, sy / 2)
    pts = []
    for (qx, qy), a0 in (((1, 1), 0.0), ((-1, 1), np.pi / 2), ((-1, -1), np.pi), ((1, -1), 1.5 * np.pi)):
        ccx, ccy = qx * (sx / 2 - c), qy * (sy / 2 - c)
        for a in np.linspace(a0, a0 + np.pi / 2, n):
            pts.append((ccx + c * np.cos(a), ccy + c * np.sin(a)))
    return np.asarray(pts)
