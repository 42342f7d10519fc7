"""The manifest: one row per work item (an image and the tasks to label on it)."""

from __future__ import annotations

import pyarrow as pa

INTRINSICS_FIELDS = ("fx", "fy", "cx", "cy")

MANIFEST_SCHEMA = pa.schema(
    [
        pa.field("item_id", pa.string(), nullable=False),
        pa.field("source", pa.string()),  # umd | agd20k | folder | file
        pa.field("rel_path", pa.string()),  # the image's path relative to the dataset root
        pa.field("rgb_path", pa.string(), nullable=False),
        pa.field("depth_path", pa.string()),  # uint16 PNG in millimetres, or null
        pa.field("label_path", pa.string()),  # ground truth (UMD label.mat, AGD20K GT png), or null
        pa.field("intrinsics", pa.list_(pa.float64(), 4)),  # fx, fy, cx, cy (zero-based pixels), or null
        pa.field("objects", pa.list_(pa.string())),  # object names to detect
        pa.field("tasks", pa.list_(pa.string())),  # affordances to label
        pa.field("split", pa.string()),  # train | test | seen | unseen | ...
    ]
)

# What each column means; the README's table is generated from this.
MANIFEST_DOCS = {
    "item_id": "stable id: the image's path relative to the root without extension (+ ':task' for per-task rows)",
    "source": "where the row came from: umd, agd20k, folder or file",
    "rel_path": "the image's path relative to the dataset root",
    "rgb_path": "absolute path of the RGB image",
    "depth_path": "absolute path of a uint16 depth PNG in millimetres (optional)",
    "label_path": "ground truth: UMD label.mat or AGD20K GT png (optional)",
    "intrinsics": "[fx, fy, cx, cy] in zero-based pixels (optional)",
    "objects": "object names the detector looks for",
    "tasks": "affordances (tasks) to label; one record per task",
    "split": "dataset split of the row (optional)",
}

REQUIRED_COLUMNS = ("item_id", "rgb_path", "tasks")
