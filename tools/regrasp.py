"""Grasps for corrected masks. A reviewer's mask replaces the run's, so the grasps planned on the old mask
are no label any more: `oval import` plans new ones with the run's own grasp backend, options and tasks
(OUT's run.json), the way the grasp stage does in a run (the same stage, in this process, no Ray)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from schemas.status import Status
from stages.grasp.base import DEFAULT_GRASP_TASKS, GRASP_PLANNERS
from stages.grasp.stage import GraspStage
from storage.datafiles import set_max_image_pixels
from storage.errors import RunError, SpecError

GRASP_OFF = ("", "none", "off")
Regrasp = Callable[[list[dict[str, Any]]], None]


def run_grasp_backend(run_json: dict[str, Any] | None) -> tuple[str, list[str], dict[str, Any]]:
    """(backend spec, tasks, options) of the run's [grasp] section, as run.json recorded them."""
    grasp = ((run_json or {}).get("config") or {}).get("grasp") or {}
    if not isinstance(grasp, dict):
        raise RunError("run.json: config.grasp must be an object")
    backend = grasp.get("backend", "none")
    tasks = grasp.get("tasks") or list(DEFAULT_GRASP_TASKS)
    options = grasp.get("options") or {}
    if not isinstance(backend, str) or not isinstance(tasks, list) or not isinstance(options, dict):
        raise RunError("run.json: config.grasp has a backend that is not a string, or tasks / options of the "
                       "wrong type")
    return backend.strip(), [str(t) for t in tasks], options


def grasp_planner_of(run_json: dict[str, Any] | None) -> Regrasp | None:
    """A function that plans grasps on the given records' masks in place (None: the run planned none)."""
    backend, tasks, options = run_grasp_backend(run_json)
    if backend.lower() in GRASP_OFF:
        return None
    if "<redacted>" in options.values():
        raise RunError(f"run.json: the grasp backend {backend!r} has redacted options; plan grasps in a new run")
    pixels = (((run_json or {}).get("config") or {}).get("run") or {}).get("max_image_pixels")
    if isinstance(pixels, int) and not isinstance(pixels, bool) and pixels > 0:
        set_max_image_pixels(pixels)
    try:
        stage = GraspStage(GRASP_PLANNERS.create(backend, **options), tasks)
        stage.setup()
    except (SpecError, TypeError, ValueError) as exc:
        raise RunError(f"cannot rebuild the run's grasp backend {backend!r} from its run.json: {exc}") from exc

    def plan(rows: list[dict[str, Any]]) -> None:
        """Each row: a record with its new mask; gets the grasps, or status no_grasp / an input error."""
        for row in rows:
            row["status"], row["error"] = Status.PENDING.value, None
            row["grasps"], row["grasp_frame"], row["world_from_camera"] = [], None, None
        stage(rows)
        for row in rows:
            if row["status"] == Status.PENDING.value:
                row["status"] = Status.OK.value

    return plan
