"""The grasp stage: grasps on the part mask from depth, for the tasks that call for a grasp."""

from __future__ import annotations

from schemas.rle import decode_mask
from schemas.status import Status
from stages.base import Batch, Stage
from stages.grasp.base import DEFAULT_GRASP_TASKS, GraspPlanner, GraspRequest
from storage.datafiles import load_depth


class GraspStage(Stage):
    name = "grasp"
    reads = ("task", "mask", "depth_path", "intrinsics")
    writes = ("grasps", "grasp_frame", "world_from_camera")

    def __init__(self, planner: GraspPlanner, tasks: list[str] | tuple[str, ...] = DEFAULT_GRASP_TASKS):
        self.planner = planner
        self.resources = planner.resources
        self.tasks = set(tasks)
        self._info: dict = {}

    def setup(self) -> None:
        self.planner.setup()
        self._info = {"grasp": {**self.planner.info(), "tasks": sorted(self.tasks)}}

    def info(self) -> dict:
        return self._info

    def _wants(self, task: str) -> bool:
        return "*" in self.tasks or task in self.tasks

    def process(self, rows: Batch) -> None:
        for row in rows:
            if not self._wants(row["task"]) or row["mask"] is None:
                continue
            if not row.get("depth_path"):
                row["status"], row["error"] = Status.NO_GRASP.value, "no depth image for this item"
                continue
            if not row.get("intrinsics"):
                row["status"], row["error"] = Status.NO_GRASP.value, "no camera intrinsics for this item"
                continue
            mask = decode_mask(row["mask"])
            depth = load_depth(row["depth_path"], mask.shape)
            result = self.planner.plan(GraspRequest(depth, mask, tuple(row["intrinsics"]), row))
            row["grasp_frame"] = result.frame
            row["world_from_camera"] = result.world_from_camera
            row["grasps"] = result.grasps
            if not result.grasps:
                row["status"] = Status.NO_GRASP.value
                row["error"] = result.reason or "no grasp found on the part mask"
