"""Stable item ids: the image's path relative to the dataset root, without extension (+ ':task')."""

from __future__ import annotations

from pathlib import Path, PurePosixPath


def item_id(root: Path, image: Path, task: str | None = None, strip_suffix: str = "") -> str:
    rel = PurePosixPath(image.resolve().relative_to(root.resolve()).as_posix())
    stem = rel.as_posix()[: -len(rel.suffix)] if rel.suffix else rel.as_posix()
    if strip_suffix and stem.endswith(strip_suffix):
        stem = stem[: -len(strip_suffix)]
    return f"{stem}:{task}" if task else stem
