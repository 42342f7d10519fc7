"""Procedural tools with labelled parts, one builder per UMD category.

A builder takes the instance's random generator and returns its parts in the tool's own frame: metres,
the table is z = 0, every part lies at z >= 0, the long axis runs along x and the footprint is centred
on the origin. Each part carries one UMD affordance id (schemas/vocab.py); the set of ids a tool's parts
carry is exactly that category's `UMD_CATEGORIES` entry (checked in `build_tool`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from schemas.vocab import UMD_AFFORDANCE_IDS, UMD_CATEGORIES
from tools.synth.mesh import (
    Mesh,
    box,
    capsule,
    extrude,
    lathe,
    merge,
    rod_between,
    rot_x,
    rot_y,
    rounded_rect,
    torus,
)

GRASP = UMD_AFFORDANCE_IDS["grasp"]
CUT = UMD_AFFORDANCE_IDS["cut"]
SCOOP = UMD_AFFORDANCE_IDS["scoop"]
CONTAIN = UMD_AFFORDANCE_IDS["contain"]
POUND = UMD_AFFORDANCE_IDS["pound"]
SUPPORT = UMD_AFFORDANCE_IDS["support"]
WRAP_GRASP = UMD_AFFORDANCE_IDS["wrap-grasp"]


@dataclass(frozen=True)
class Part:
    name: str
    mesh: Mesh
    label: int  # UMD affordance id
    color: tuple[float, float, float]  # linear RGB in [0, 1]
    specular: float = 0.0  # 0 = matte; metal ~0.5

    def moved(self, rotation: np.ndarray, translation) -> Part:
        return Part(self.name, self.mesh.transformed(rotation, translation), self.label, self.color,
                    self.specular)


# ----------------------------------------------------------------------------- colours

_HANDLE = [(0.55, 0.36, 0.20), (0.07, 0.07, 0.08), (0.70, 0.10, 0.10), (0.10, 0.25, 0.65),
           (0.15, 0.50, 0.20), (0.85, 0.68, 0.10), (0.90, 0.45, 0.10)]
_CERAMIC = [(0.92, 0.92, 0.90), (0.90, 0.85, 0.72), (0.20, 0.35, 0.70), (0.75, 0.15, 0.15),
            (0.25, 0.55, 0.35), (0.95, 0.75, 0.20), (0.35, 0.35, 0.38)]
_METAL = (0.72, 0.73, 0.76)


class _Palette:
    def __init__(self, rng: np.random.Generator):
        self.rng = rng

    def _jitter(self, c) -> tuple[float, float, float]:
        out = np.clip(np.asarray(c) * self.rng.uniform(0.85, 1.15) + self.rng.normal(0, 0.03, 3), 0.02, 1.0)
        return tuple(float(x) for x in out)

    def handle(self):
        return self._jitter(_HANDLE[self.rng.integers(len(_HANDLE))])

    def ceramic(self):
        return self._jitter(_CERAMIC[self.rng.integers(len(_CERAMIC))])

    def metal(self):
        return self._jitter(_METAL)


# ----------------------------------------------------------------------------- part helpers


def _container(r_bot: float, r_top: float, height: float, wall: float, n: int = 6,
               segments: int = 40) -> tuple[Mesh, Mesh]:
    """Open-topped vessel: (outer wall + bottom + rim, inner wall + inner floor)."""
    zs = np.linspace(0.0, height, n)
    rs = r_bot + (r_top - r_bot) * zs / height
    outer = [(0.0, 0.0)] + list(zip(rs, zs, strict=True)) + [(r_top - wall, height)]
    inner_r = rs[::-1] - wall
    inner_z = np.maximum(zs[::-1], wall)
    inner = list(zip(inner_r, inner_z, strict=True)) + [(0.0, wall)]
    return lathe(outer, segments), lathe(inner, segments)


def _shell(radius: float, depth: float, thickness: float, n: int = 8, segments: int = 32) -> tuple[Mesh, Mesh]:
    """Curved bowl (an ellipsoid cap opening upwards): (outer + rim, inner)."""
    phi = np.linspace(0.0, np.pi / 2, n)
    outer = np.stack([radius * np.sin(phi), depth * (1 - np.cos(phi))], -1)
    inner = np.stack([(radius - thickness) * np.sin(phi[::-1]),
                      thickness + (depth - thickness) * (1 - np.cos(phi[::-1]))], -1)
    outer_prof = np.concatenate([outer, inner[:1]])
    return lathe(outer_prof, segments), lathe(inner, segments)


def _handle_rod(length: float, radius: float, z: float | None = None) -> Mesh:
    """Rounded handle along x from x = -length to 0, lying on the table (or centred at height z)."""
    zc = radius if z is None else z
    return capsule(radius, length).transformed(rot_y(np.pi / 2), (-length, 0.0, zc))


def _flat_handle(length: float, width: float, height: float, z0: float = 0.0) -> Mesh:
    outline = rounded_rect(length, width, min(width, height) * 0.45) + np.array([-length / 2, 0.0])
    return extrude(outline, z0, z0 + height)


def _u(rng: np.random.Generator, a: float, b: float) -> float:
    return float(rng.uniform(a, b))


# ----------------------------------------------------------------------------- builders


def _knife(rng, pal):
    hl, hw, hh = _u(rng, 0.09, 0.12), _u(rng, 0.018, 0.024), _u(rng, 0.014, 0.020)
    bl, bw, bt = _u(rng, 0.10, 0.16), _u(rng, 0.020, 0.032), 0.002
    blade = [(0, -bw / 2), (0.7 * bl, -bw / 2), (0.92 * bl, -0.1 * bw), (bl, 0.45 * bw), (0, bw / 2)]
    zc = hh / 2
    return [
        Part("handle", _flat_handle(hl, hw, hh), GRASP, pal.handle()),
        Part("blade", extrude(blade, zc - bt / 2, zc + bt / 2), CUT, pal.metal(), 0.6),
    ]


def _saw(rng, pal):
    hl, hw, hh = _u(rng, 0.10, 0.13), _u(rng, 0.045, 0.060), _u(rng, 0.020, 0.028)
    bl, bw0, bw1 = _u(rng, 0.18, 0.24), _u(rng, 0.07, 0.10), _u(rng, 0.035, 0.05)
    blade = [(0, -bw0 / 2), (bl, -bw1 / 2), (bl, bw1 / 2), (0, bw0 / 2)]
    zc = hh / 2
    return [
        Part("handle", _flat_handle(hl, hw, hh), GRASP, pal.handle()),
        Part("blade", extrude(blade, zc - 0.0008, zc + 0.0008), CUT, pal.metal(), 0.6),
    ]


def _spoon(rng, pal, scale: float = 1.0, label: int = SCOOP):
    hl = _u(rng, 0.10, 0.14) * scale
    ax, r, d = _u(rng, 1.3, 1.6), _u(rng, 0.017, 0.022) * scale, _u(rng, 0.007, 0.011) * scale
    outer, inner = _shell(r, d, 0.0015)
    bowl = merge(outer, inner).scaled(ax, 1.0, 1.0).transformed(None, (ax * r * 0.95, 0.0, 0.0))
    t = 0.003
    handle = extrude([(-hl, -0.007 * scale), (0, -0.003 * scale), (0, 0.003 * scale), (-hl, 0.007 * scale)],
                     d - t, d)
    return [
        Part("handle", handle, GRASP, pal.metal(), 0.5),
        Part("bowl", bowl, label, pal.metal(), 0.5),
    ]


def _scoop(rng, pal):
    hl, hr = _u(rng, 0.09, 0.12), _u(rng, 0.011, 0.014)
    ax, r, d = _u(rng, 1.2, 1.5), _u(rng, 0.035, 0.045), _u(rng, 0.025, 0.035)
    outer, inner = _shell(r, d, 0.002)
    bowl = merge(outer, inner).scaled(ax, 1.0, 1.0).transformed(None, (ax * r * 0.97, 0.0, 0.0))
    return [
        Part("handle", _handle_rod(hl, hr, z=d * 0.6), GRASP, pal.handle()),
        Part("bowl", bowl, SCOOP, pal.metal(), 0.4),
    ]


def _ladle(rng, pal):
    r, d = _u(rng, 0.035, 0.05), _u(rng, 0.03, 0.045)
    length = _u(rng, 0.16, 0.22)
    outer, inner = _shell(r, d, 0.002)
    handle = rod_between((r * 0.9, 0, d), (r + length, 0, 0.006), 0.006)
    return [
        Part("bowl", merge(outer, inner), CONTAIN, pal.metal(), 0.5),
        Part("handle", handle, GRASP, pal.handle()),
    ]


def _trowel(rng, pal):
    hl, hr = _u(rng, 0.10, 0.13), _u(rng, 0.012, 0.016)
    nl, bl, bw = _u(rng, 0.03, 0.05), _u(rng, 0.12, 0.16), _u(rng, 0.06, 0.08)
    blade = [(0, -bw / 2), (0.6 * bl, -bw / 2), (bl, 0), (0.6 * bl, bw / 2), (0, bw / 2)]
    return [
        Part("handle", merge(_handle_rod(hl, hr), rod_between((0, 0, hr), (nl, 0, 0.002), 0.004)),
             GRASP, pal.handle()),
        Part("blade", extrude([(x + nl, y) for x, y in blade], 0.0, 0.002), SCOOP, pal.metal(), 0.4),
    ]


def _turner(rng, pal):
    hl, hr = _u(rng, 0.11, 0.15), _u(rng, 0.010, 0.013)
    nl, bl, bw = _u(rng, 0.04, 0.07), _u(rng, 0.07, 0.10), _u(rng, 0.06, 0.08)
    neck = extrude([(0, -0.006), (nl, -0.01), (nl, 0.01), (0, 0.006)], 0.002, 0.004)
    blade = rounded_rect(bl, bw, 0.012) + np.array([nl + bl / 2, 0.0])
    return [
        Part("handle", merge(_handle_rod(hl, hr), neck), GRASP, pal.handle()),
        Part("blade", extrude(blade, 0.0, 0.002), SUPPORT, pal.metal() if rng.random() < 0.5 else pal.handle(),
             0.3),
    ]


def _shovel(rng, pal):
    hl, hr = _u(rng, 0.14, 0.18), _u(rng, 0.012, 0.016)
    bl, bw = _u(rng, 0.11, 0.14), _u(rng, 0.08, 0.11)
    blade = [(0, -bw / 2), (0.8 * bl, -bw / 2), (bl, -0.15 * bw), (bl, 0.15 * bw), (0.8 * bl, bw / 2),
             (0, bw / 2)]
    return [
        Part("handle", merge(_handle_rod(hl, hr), rod_between((0, 0, hr), (0.03, 0, 0.003), 0.006)),
             GRASP, pal.handle()),
        Part("blade", extrude([(x + 0.03, y) for x, y in blade], 0.0, 0.0025), SUPPORT, pal.metal(), 0.4),
    ]


def _hammer(rng, pal):
    hl, hw, hh = _u(rng, 0.20, 0.26), _u(rng, 0.022, 0.028), _u(rng, 0.018, 0.024)
    sx, sy, sz = _u(rng, 0.024, 0.032), _u(rng, 0.09, 0.12), _u(rng, 0.026, 0.034)
    z0 = (sz - hh) / 2
    head = box(sx, sy, sz, (sx / 2, 0.0, sz / 2))
    return [
        Part("handle", _flat_handle(hl, hw, hh, z0), GRASP, pal.handle()),
        Part("head", head, POUND, pal.metal(), 0.5),
    ]


def _mallet(rng, pal):
    hl, hr = _u(rng, 0.18, 0.24), _u(rng, 0.011, 0.014)
    r, length = _u(rng, 0.03, 0.04), _u(rng, 0.08, 0.11)
    head = rod_between((r, -length / 2, r), (r, length / 2, r), r, rounded=False, segments=28)
    return [
        Part("handle", _handle_rod(hl, hr, z=r), GRASP, pal.handle()),
        Part("head", head, POUND, pal.handle() if rng.random() < 0.5 else (0.6, 0.45, 0.3)),
    ]


def _tenderizer(rng, pal):
    hl, hr = _u(rng, 0.14, 0.18), _u(rng, 0.011, 0.014)
    s, h = _u(rng, 0.05, 0.065), _u(rng, 0.04, 0.05)
    bumps = [box(s / 5, s / 5, 0.004, (s / 2 + dx * s / 3, dy * s / 3, h + 0.002))
             for dx in (-1, 0, 1) for dy in (-1, 0, 1)]
    head = merge(box(s, s, h, (s / 2, 0.0, h / 2)), *bumps)
    return [
        Part("handle", _handle_rod(hl, hr, z=h / 2), GRASP, pal.handle()),
        Part("head", head, POUND, pal.metal(), 0.5),
    ]


def _scissors(rng, pal, scale: float = 1.0):
    loop_r, bl = _u(rng, 0.012, 0.016) * scale, _u(rng, 0.07, 0.10) * scale
    spread = _u(rng, 0.004, 0.012) * scale
    loops = [torus(loop_r, 0.0035 * scale, 24, 8).transformed(None, (-0.045 * scale, s * 0.018 * scale,
                                                                      0.0035 * scale)) for s in (-1, 1)]
    shanks = [rod_between((-0.045 * scale + loop_r, s * 0.012 * scale, 0.0035 * scale), (0, 0, 0.0035 * scale),
                          0.003 * scale) for s in (-1, 1)]
    blades = [extrude([(0, -0.006 * scale), (bl, s * spread - 0.0015), (bl, s * spread + 0.0015),
                       (0, 0.006 * scale)], z, z + 0.0015) for s, z in ((-1, 0.002), (1, 0.0035))]
    return [
        Part("handle", merge(*loops, *shanks), GRASP, pal.handle()),
        Part("blade", merge(*blades), CUT, pal.metal(), 0.6),
    ]


def _shears(rng, pal):
    hl, bl = _u(rng, 0.10, 0.13), _u(rng, 0.07, 0.09)
    open_w = _u(rng, 0.05, 0.08)
    handles = [rod_between((-0.005, 0, 0.009), (-hl, s * open_w / 2, 0.009), 0.009) for s in (-1, 1)]
    blades = [extrude([(0, -0.01), (bl, s * 0.012 - 0.003), (bl, s * 0.012 + 0.003), (0, 0.01)], z, z + 0.002)
              for s, z in ((-1, 0.006), (1, 0.009))]
    return [
        Part("handle", merge(*handles), GRASP, pal.handle()),
        Part("blade", merge(*blades), CUT, pal.metal(), 0.6),
    ]


def _cup(rng, pal):
    rb, h = _u(rng, 0.025, 0.035), _u(rng, 0.07, 0.11)
    rt = rb * _u(rng, 1.1, 1.4)
    outer, inner = _container(rb, rt, h, 0.003)
    c = pal.ceramic()
    return [
        Part("outer body", outer, WRAP_GRASP, c),
        Part("inner body", inner, CONTAIN, tuple(min(1.0, x * 1.05) for x in c)),
    ]


def _mug(rng, pal):
    r, h = _u(rng, 0.035, 0.045), _u(rng, 0.08, 0.10)
    outer, inner = _container(r, r, h, 0.004)
    c = pal.ceramic()
    m = h * _u(rng, 0.28, 0.34)
    handle = torus(m, 0.006, 20, 8, sweep=(-np.pi / 2, np.pi / 2)).transformed(rot_x(np.pi / 2),
                                                                              (r - 0.002, 0.0, h / 2))
    return [
        Part("outer body", outer, WRAP_GRASP, c),
        Part("inner body", inner, CONTAIN, tuple(min(1.0, x * 1.05) for x in c)),
        Part("handle", handle, GRASP, c),
    ]


def _pot(rng, pal):
    r, h = _u(rng, 0.07, 0.09), _u(rng, 0.08, 0.12)
    outer, inner = _container(r, r, h, 0.003, segments=48)
    handles = [torus(0.022, 0.005, 16, 8, sweep=(-np.pi / 2, np.pi / 2)).transformed(
        None if s > 0 else np.diag([-1.0, -1.0, 1.0]), (s * (r - 0.004), 0.0, h * 0.85)) for s in (-1, 1)]
    c = pal.metal() if rng.random() < 0.6 else pal.ceramic()
    return [
        Part("outer body", merge(outer, *handles), WRAP_GRASP, c, 0.4),
        Part("inner body", inner, CONTAIN, c, 0.4),
    ]


def _bowl(rng, pal):
    r, d = _u(rng, 0.06, 0.09), _u(rng, 0.04, 0.06)
    outer, inner = _shell(r, d, 0.004, n=10, segments=48)
    foot = lathe([(0, 0), (r * 0.4, 0), (r * 0.4, 0.006)], 48)
    lift = 0.006
    c = pal.ceramic()
    return [Part("body", merge(outer, inner).transformed(None, (0, 0, lift)), CONTAIN, c),
            Part("foot", foot, CONTAIN, c)]


BUILDERS: dict[str, Callable[[np.random.Generator, _Palette], list[Part]]] = {
    "bowl": _bowl,
    "cup": _cup,
    "hammer": _hammer,
    "knife": _knife,
    "ladle": _ladle,
    "mallet": _mallet,
    "mug": _mug,
    "pot": _pot,
    "saw": _saw,
    "scissors": _scissors,
    "scoop": _scoop,
    "shears": _shears,
    "shovel": _shovel,
    "spoon": _spoon,
    "tenderizer": _tenderizer,
    "trowel": _trowel,
    "turner": _turner,
}


def build_tool(category: str, rng: np.random.Generator) -> list[Part]:
    """The parts of one tool instance, footprint centred on the origin, resting on z = 0."""
    if category not in BUILDERS:
        raise ValueError(f"unknown UMD category {category!r}; known: {', '.join(sorted(BUILDERS))}")
    parts = BUILDERS[category](rng, _Palette(rng))
    labels = {p.label for p in parts}
    if labels != set(UMD_CATEGORIES[category]):  # a builder bug, not user input
        raise AssertionError(f"{category} parts carry ids {sorted(labels)}, vocab says {UMD_CATEGORIES[category]}")
    lo = np.min([p.mesh.bounds()[0] for p in parts], axis=0)
    hi = np.max([p.mesh.bounds()[1] for p in parts], axis=0)
    shift = (-(lo[0] + hi[0]) / 2, -(lo[1] + hi[1]) / 2, -lo[2])
    return [p.moved(np.eye(3), shift) for p in parts]

