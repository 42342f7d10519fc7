"""A folder of images (optionally with depth beside each one) -> a manifest."""

from __future__ import annotations

from pathlib import Path

import pyarrow as pa

from manifests.errors import ManifestError
from manifests.ids import item_id
from schemas.manifest import MANIFEST_SCHEMA

_IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".webp")


def parse_intrinsics(text: str | None) -> list[float] | None:
    if not text:
        return None
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError as exc:
        raise ManifestError(f"--intrinsics {text!r}: expected four numbers fx,fy,cx,cy") from exc
    if len(values) != 4:
        raise ManifestError(f"--intrinsics {text!r}: expected four numbers fx,fy,cx,cy")
    return values


def build_folder_manifest(
    folder: str | Path,
    objects: list[str],
    tasks: list[str],
    depth_suffix: str | None = None,
    intrinsics: list[float] | None = None,
) -> pa.Table:
    root = Path(folder).resolve()
    if not root.is_dir():
        raise ManifestError(f"image folder not found: {root}")
    if not tasks:
        raise ManifestError("--tasks: at least one task is needed")
    rows = []
    for img in sorted(p for p in root.rglob("*") if p.suffix.lower() in _IMAGE_SUFFIXES and p.is_file()):
        if depth_suffix and img.name.endswith(depth_suffix):
            continue
        depth = img.with_name(img.stem + depth_suffix) if depth_suffix else None
        rows.append(
            {
                "item_id": item_id(root, img),
                "source": "folder",
                "rel_path": img.relative_to(root).as_posix(),
                "rgb_path": str(img),
                "depth_path": str(depth) if depth is not None and depth.is_file() else None,
                "label_path": None,
                "intrinsics": intrinsics,
                "objects": objects,
                "tasks": tasks,
                "split": None,
            }
        )
    return pa.Table.from_pylist(rows, schema=MANIFEST_SCHEMA)
