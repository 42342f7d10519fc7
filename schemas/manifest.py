"""The manifest: one row per work item (an image and the tasks to label on it)."""

from __future__ import annotations

import pyarrow as pa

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

REQUIRED_COLUMNS = ("item_id", "rgb_path", "tasks")
