"""Per-frame scene randomisation: tool pose on the table, camera, table look, light."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tools.synth.camera import Camera, look_at, umd_camera
from tools.synth.mesh import rot_z
from tools.synth.render import Light, Table
from tools.synth.shapes import Part

# Camera distance to the look-at point on the table (UMD frames were taken at roughly this range).
DISTANCE_RANGE = (0.5, 0.9)
TILT_DEG_RANGE = (10.0, 35.0)  # angle of the optical axis from straight down

_TABLE_COLORS = [(0.62, 0.45, 0.30), (0.50, 0.34, 0.22), (0.75, 0.62, 0.45), (0.80, 0.80, 0.78),
                 (0.55, 0.55, 0.57), (0.35, 0.30, 0.28)]


@dataclass(frozen=True)
class FrameScene:
    parts: list[Part]  # world frame
    table: Table
    camera: Camera
    light: Light
    tool_xy: tuple[float, float]
    tool_yaw: float
    target: tuple[float, float, float]  # the table point the optical axis goes through
    distance: float  # camera centre to `target`, metres (= z-depth of `target`)
    tilt_deg: float

    def meta(self) -> dict:
        return {
            "K": self.camera.K.tolist(),
            "world_to_cam": self.camera.world_to_cam.tolist(),
            "camera_distance_m": self.distance,
            "camera_tilt_deg": self.tilt_deg,
            "look_at": list(self.target),
            "tool_xy_m": list(self.tool_xy),
            "tool_yaw_rad": self.tool_yaw,
            "table_z_m": 0.0,
        }


def sample_scene(tool: list[Part], rng: np.random.Generator) -> FrameScene:
    """Place `tool` (in its own frame) on a table and pick a camera, from `rng` alone."""
    yaw = float(rng.uniform(0.0, 2 * np.pi))
    xy = (float(rng.uniform(-0.03, 0.03)), float(rng.uniform(-0.03, 0.03)))
    rot = rot_z(yaw)
    parts = [p.moved(rot, (xy[0], xy[1], 0.0)) for p in tool]

    target = (float(rng.uniform(-0.02, 0.02)), float(rng.uniform(-0.02, 0.02)), 0.0)
    distance = float(rng.uniform(*DISTANCE_RANGE))
    tilt = float(rng.uniform(*TILT_DEG_RANGE))
    azimuth = float(rng.uniform(0.0, 2 * np.pi))
    roll = float(np.deg2rad(rng.normal(0.0, 3.0)))
    ta = np.deg2rad(tilt)
    eye = np.asarray(target) + distance * np.array([np.sin(ta) * np.cos(azimuth), np.sin(ta) * np.sin(azimuth),
                                                    np.cos(ta)])
    camera = umd_camera(look_at(eye, target, roll))

    table = Table(
        size=(float(rng.uniform(1.2, 1.8)), float(rng.uniform(0.8, 1.2))),
        center=(float(rng.uniform(-0.15, 0.15)), float(rng.uniform(-0.15, 0.15))),
        yaw=float(rng.uniform(0.0, np.pi)),
        color=tuple(float(c) for c in np.asarray(_TABLE_COLORS[rng.integers(len(_TABLE_COLORS))])
                    * rng.uniform(0.9, 1.1)),
        grain_freq=float(rng.choice([0.0, rng.uniform(20.0, 60.0)])),
        grain_angle=float(rng.uniform(0.0, np.pi)),
        grain_strength=float(rng.uniform(0.04, 0.12)),
    )
    el, az = np.deg2rad(rng.uniform(45.0, 80.0)), rng.uniform(0.0, 2 * np.pi)
    light = Light(direction=(float(np.cos(el) * np.cos(az)), float(np.cos(el) * np.sin(az)), float(np.sin(el))),
                  ambient=float(rng.uniform(0.3, 0.45)), diffuse=float(rng.uniform(0.55, 0.7)))
    return FrameScene(parts, table, camera, light, xy, yaw, target, distance, tilt)
