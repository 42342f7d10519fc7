"""The grasp planner protocol: parallel-jaw grasps on a part mask from a depth image."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from stages.base import Resources, Row
from stages.registry import Registry

# The tasks that call for a grasp unless [grasp] tasks says otherwise ("*" = every task).
DEFAULT_GRASP_TASKS = ("grasp", "wrap-grasp", "hold", "pick_up", "lift", "carry")


@dataclass
class GraspRequest:
    depth: np.ndarray  # HxW float32 metres, 0 = no reading
    mask: np.ndarray  # HxW bool part mask
    intrinsics: tuple[float, float, float, float]  # fx, fy, cx, cy
    row: Row


@dataclass
class GraspResult:
    grasps: list[dict[str, Any]] = field(default_factory=list)  # schemas.record.GRASP_STRUCT rows
    frame: str | None = None  # extrinsics | table_plane | camera
    world_from_camera: list[float] | None = None  # row-major 4x4
    reason: str = ""  # why there are no grasps, when there are none


class GraspPlanner(Protocol):
    spec: str
    resources: Resources

    def setup(self) -> None: ...

    def plan(self, request: GraspRequest) -> GraspResult: ...

    def info(self) -> dict[str, Any]: ...


GRASP_PLANNERS: Registry[GraspPlanner] = Registry("grasp")
GRASP_PLANNERS.register_lazy("antipodal", "stages.grasp.antipodal")
