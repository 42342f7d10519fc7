"""Contact-GraspNet predictions of a run: one `.npz` per record with grasps.

Keys (plain arrays, no pickle; `np.load(path)` reads them):
- `pred_grasps_cam` (N, 4, 4) float32: the grasp in the OpenCV camera frame with Contact-GraspNet's
  gripper axes: x = closing (base) direction, y = approach x closing, z = approach; the origin lies
  `gripper_depth` (default 0.1034 m, the Franka hand) back along the approach from the point between
  the fingertips, as Contact-GraspNet's `build_6d_grasp` places it;
- `scores` (N,) float32: the planner's score;
- `contact_pts` (N, 3) float32: the first contact point (m, camera frame);
- `gripper_openings` (N,) float32: the width at the contacts (m).

Contact-GraspNet's own files hold a dict {segment id: array} per key (pickled); these hold the one part
segment's arrays. File names and index.jsonl as for the GraspNet export (tools/export/graspnet.py).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer

from storage.atomic import atomic_write
from storage.errors import RunError
from tools.export.graspnet import grasp_records, unique_stems, write_index

FRANKA_GRIPPER_DEPTH = 0.1034  # Contact-GraspNet's distance from the gripper frame to the baseline (m)


def contact_graspnet_arrays(grasps: list[dict[str, Any]], gripper_depth: float) -> dict[str, np.ndarray]:
    n = len(grasps)
    rot = np.array([g["rotation"] for g in grasps], dtype=np.float64).reshape(n, 3, 3)
    trans = np.array([g["translation"] for g in grasps], dtype=np.float64).reshape(n, 3)
    depth = np.array([g["depth"] for g in grasps], dtype=np.float64)
    approach, closing = rot[:, :, 0], rot[:, :, 1]
    tips = trans + depth[:, None] * approach
    poses = np.zeros((n, 4, 4))
    poses[:, :3, 0] = closing
    poses[:, :3, 1] = np.cross(approach, closing)
    poses[:, :3, 2] = approach
    poses[:, :3, 3] = tips - gripper_depth * approach
    poses[:, 3, 3] = 1.0
    contacts = np.array([g["contact_points"][:3] for g in grasps], dtype=np.float32).reshape(n, 3)
    return {
        "pred_grasps_cam": poses.astype(np.float32),
        "scores": np.array([g["score"] for g in grasps], dtype=np.float32),
        "contact_pts": contacts,
        "gripper_openings": np.array([g["width"] for g in grasps], dtype=np.float32),
    }


def export_contact_graspnet(
    out_dir: Path, dest: Path, gripper_depth: float = FRANKA_GRIPPER_DEPTH
) -> dict[str, Any]:
    """Write the Contact-GraspNet npz files of the run in `out_dir` under `dest`; returns a summary."""
    if not np.isfinite(gripper_depth) or gripper_depth < 0:
        raise RunError(f"--gripper-depth must be a finite number >= 0, got {gripper_depth}")
    dest = Path(dest)
    entries = []
    for r, stem in unique_stems(grasp_records(out_dir)):
        arrays = contact_graspnet_arrays(r["grasps"], gripper_depth)
        atomic_write(dest / f"{stem}.npz", lambda fh, arrays=arrays: np.savez(fh, **arrays))
        entries.append(
            {
                "item_id": r["item_id"],
                "task": r["task"],
                "file": f"{stem}.npz",
                "num_grasps": len(r["grasps"]),
                "object_label": r["object_label"],
                "grasp_frame": r["grasp_frame"],
                "world_from_camera": r["world_from_camera"],
                "gripper_depth": gripper_depth,
            }
        )
    write_index(dest, entries)
    return {"files": len(entries), "grasps": sum(e["num_grasps"] for e in entries)}


def contact_graspnet(
    out: Annotated[
        Path, typer.Argument(help="The run directory (the -o of `oval label`).", show_default=False)
    ],
    output: Annotated[Path, typer.Option("-o", "--output", help="Folder to write.", show_default=False)],
    gripper_depth: Annotated[
        float, typer.Option("--gripper-depth", help="Gripper frame to fingertip baseline (m).")
    ] = FRANKA_GRIPPER_DEPTH,
) -> None:
    """Export a run's grasps as Contact-GraspNet npz files, one per record.

    Keys: pred_grasps_cam (N, 4, 4), scores (N,), contact_pts (N, 3),
    gripper_openings (N,); OpenCV camera frame, metres. See
    docs/grasps.md.

    Examples:

        oval export contact-graspnet runs/umd -o runs/umd/cgn
    """
    from tools.errors import usage_errors

    with usage_errors(RunError):
        summary = export_contact_graspnet(out, output, gripper_depth)
    typer.echo(f"wrote {summary['files']} files ({summary['grasps']} grasps) to {output}")
