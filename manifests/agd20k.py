"""AGD20K: one row per (test image, affordance) that has a GT heatmap; object from the folder."""

from __future__ import annotations

from pathlib import Path

import pyarrow as pa

from manifests.errors import ManifestError
from manifests.ids import item_id
from schemas.manifest import MANIFEST_SCHEMA
from schemas.vocab import AGD20K_SEEN, AGD20K_UNSEEN

SPLITS = {"seen": ("Seen", AGD20K_SEEN), "unseen": ("Unseen", AGD20K_UNSEEN)}
_IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")


def build_agd20k_manifest(root: str | Path, split: str = "seen") -> pa.Table:
    root = Path(root).resolve()
    if not root.is_dir():
        raise ManifestError(f"AGD20K root not found: {root}")
    if split not in SPLITS:
        raise ManifestError(f"unknown AGD20K split {split!r}; use seen or unseen")
    folder, vocab = SPLITS[split]
    base = root / folder / "testset"
    ego, gt_root = base / "egocentric", base / "GT"
    for d in (ego, gt_root):
        if not d.is_dir():
            raise ManifestError(f"AGD20K {split} folder not found: {d}")
    rows = []
    for aff_dir in sorted(p for p in ego.iterdir() if p.is_dir()):
        aff = aff_dir.name
        if aff not in vocab:
            raise ManifestError(f"{aff_dir}: affordance {aff!r} is not in the AGD20K {split} vocabulary")
        for obj_dir in sorted(p for p in aff_dir.iterdir() if p.is_dir()):
            for img in sorted(p for p in obj_dir.iterdir() if p.suffix.lower() in _IMAGE_SUFFIXES):
                gt = gt_root / aff / obj_dir.name / f"{img.stem}.png"
                if not gt.is_file():
                    continue  # only images with a GT file are scored
                rows.append(
                    {
                        "item_id": item_id(root, img, task=aff),
                        "source": "agd20k",
                        "rel_path": img.relative_to(root).as_posix(),
                        "rgb_path": str(img),
                        "depth_path": None,
                        "label_path": str(gt),
                        "intrinsics": None,
                        "objects": [obj_dir.name],
                        "tasks": [aff],
                        "split": split,
                    }
                )
    return pa.Table.from_pylist(rows, schema=MANIFEST_SCHEMA)
