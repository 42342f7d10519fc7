"""Part masks of a run as an Ultralytics YOLO segmentation dataset.

    DIR/dataset.yaml                 path, train / val / test, names {class index: name}
    DIR/images/<split>/<name>.<ext>  the item's RGB (a symlink to the original, or a copy with --copy-images;
                                     always a copy of an image in object storage)
    DIR/labels/<split>/<name>.txt    one line per polygon: `class x1 y1 x2 y2 ...`, normalised to [0, 1]
    DIR/index.jsonl                  item_id, split, image, label, tasks

Polygons are the outer contours of each record's mask (OpenCV `findContours`, `RETR_EXTERNAL`,
`CHAIN_APPROX_SIMPLE`): one line per connected piece; holes are filled (YOLO polygons have none).
`<split>` is the manifest's `split` of the item (`all` when it has none). `<name>` is the item id's
components joined by `__` (safe characters, bounded), so no item id can put an `images` folder inside
the image path (Ultralytics finds a label by replacing the last `/images/` with `/labels/`).
Class indices are 0, 1, ... over the category list: UMD runs list UMD's seven affordances in label-id
order, AGD20K runs AGD20K's 36 in their fixed order, a `--categories-file` its categories by id, any other
run its sorted task names; the same task has the same index in every run of a kind.
"""

from __future__ import annotations

import json
import os
import shutil
from collections import defaultdict
from pathlib import Path
from typing import Annotated, Any

import cv2
import numpy as np
import typer
from tqdm import tqdm

from schemas.rle import decode_mask
from schemas.vocab import AGD20K_SEEN, UMD_AFFORDANCES
from storage.atomic import atomic_folder, atomic_write_text
from storage.errors import InputError, RunError
from storage.fs import is_uri, read_bytes, suffix
from storage.paths import bounded, check_plan, safe_component
from storage.run_folder import read_records
from tools.export.coco import CategoryMode, category_ids
from tools.progress import ProgressOpt, RunDirArg

COLUMNS = ["item_id", "task", "status", "mask", "split", "source", "rgb_path"]
IMAGE_SUFFIXES = {".bmp", ".dng", ".jpeg", ".jpg", ".mpo", ".png", ".tif", ".tiff", ".webp", ".pfm"}


def class_names(tasks: set[str], sources: set[str | None], categories_file: Path | None) -> tuple[list[str], str]:
    """The class list (index = YOLO class id) and where it comes from."""
    ids, how = category_ids(tasks, CategoryMode.TASK, sources, categories_file)
    if how == "umd":
        return [UMD_AFFORDANCES[i] for i in sorted(UMD_AFFORDANCES)], how
    if how == "agd20k":
        return list(AGD20K_SEEN), how
    return sorted(ids, key=lambda n: ids[n]), how


def polygons(mask: np.ndarray) -> list[np.ndarray]:
    """Outer contours of a boolean mask as (K, 2) float arrays of pixel (x, y), K >= 3."""
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    return [c.reshape(-1, 2).astype(np.float64) for c in contours if len(c) >= 3]


def label_lines(masks: list[tuple[int, np.ndarray]]) -> list[str]:
    """YOLO segmentation lines for (class index, mask) pairs, coordinates normalised by the image size."""
    lines = []
    for cls, mask in masks:
        h, w = mask.shape
        for poly in polygons(mask):
            xy = np.column_stack([poly[:, 0] / w, poly[:, 1] / h]).clip(0.0, 1.0).ravel()
            lines.append(" ".join([str(cls), *(f"{v:.6f}" for v in xy)]))
    return lines


def image_name(item_id: str) -> str:
    return bounded("__".join(safe_component(p) for p in item_id.split("/")))


def _yaml(dest: Path, splits: list[str], names: list[str]) -> str:
    def q(s: str) -> str:
        return json.dumps(s)  # a JSON string is a valid YAML scalar

    train = ["train"] if "train" in splits else splits
    val = ["val"] if "val" in splits else ["test"] if "test" in splits else train
    lines = [f"path: {q(str(dest.resolve()))}"]
    for key, chosen in (("train", train), ("val", val)):
        paths = [f"images/{s}" for s in chosen]
        lines.append(f"{key}: {q(paths[0])}" if len(paths) == 1 else f"{key}: [{', '.join(map(q, paths))}]")
    if "test" in splits:
        lines.append(f"test: {q('images/test')}")
    lines.append("names:")
    lines.extend(f"  {i}: {q(n)}" for i, n in enumerate(names))
    return "\n".join(lines) + "\n"


def export_yolo_seg(
    out_dir: str | Path,
    dest: Path,
    categories_file: Path | None = None,
    copy_images: bool = False,
    progress: bool = False,
) -> dict[str, Any]:
    """Write the YOLO segmentation dataset of the run in `out_dir` to `dest`; returns a summary."""
    rows = [r for r in read_records(out_dir, COLUMNS).to_pylist() if r["mask"] is not None]
    names, how = class_names({r["task"] for r in rows}, {r["source"] for r in rows}, categories_file)
    index_of = {n: i for i, n in enumerate(names)}
    items: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for r in sorted(rows, key=lambda r: (r["item_id"], r["task"])):
        items[r["item_id"]].append(r)
    planned = []
    for item_id, recs in items.items():
        split_set = {r["split"] for r in recs}
        if len(split_set) > 1 or len({r["rgb_path"] for r in recs}) > 1:
            raise RunError(f"item {item_id}: its records disagree on split or rgb_path")
        split = safe_component(recs[0]["split"] or "all")
        rgb = recs[0]["rgb_path"]
        if not rgb:
            raise RunError(f"item {item_id}: no rgb_path")
        ext = suffix(rgb)
        if ext not in IMAGE_SUFFIXES:
            raise RunError(f"item {item_id}: {rgb} is not an image type Ultralytics reads ({ext or 'no suffix'})")
        name = image_name(item_id)
        planned.append((item_id, recs, split, rgb, f"images/{split}/{name}{ext}", f"labels/{split}/{name}.txt"))
    plan = [(p[4], f"item {p[0]}") for p in planned] + [(p[5], f"item {p[0]}") for p in planned]
    check_plan(plan, ("dataset.yaml", "index.jsonl"))
    splits = sorted({p[2] for p in planned})
    entries = []
    n_polygons = 0
    with atomic_folder(Path(dest)) as tmp:
        for item_id, recs, split, rgb, img_rel, label_rel in tqdm(
            planned, desc="export yolo-seg", unit="img", disable=not progress
        ):
            lines = label_lines([(index_of[r["task"]], decode_mask(r["mask"])) for r in recs])
            n_polygons += len(lines)
            atomic_write_text(tmp / label_rel, "".join(line + "\n" for line in lines))
            target = tmp / img_rel
            target.parent.mkdir(parents=True, exist_ok=True)
            if is_uri(rgb):  # a link cannot point into a bucket: the image is copied (bounded, storage/fs.py)
                try:
                    target.write_bytes(read_bytes(rgb))
                except (InputError, OSError) as exc:
                    raise RunError(f"item {item_id}: cannot copy {rgb}: {exc}") from exc
            elif copy_images:
                try:
                    shutil.copyfile(rgb, target)
                except OSError as exc:
                    raise RunError(f"item {item_id}: cannot copy {rgb}: {exc.strerror or exc}") from exc
            else:
                os.symlink(os.path.abspath(rgb), target)
            entries.append(
                {"item_id": item_id, "split": split, "image": img_rel, "label": label_rel,
                 "tasks": [r["task"] for r in recs]}
            )
        atomic_write_text(tmp / "dataset.yaml", _yaml(Path(dest), splits, names))
        atomic_write_text(tmp / "index.jsonl", "".join(json.dumps(e) + "\n" for e in entries))
    return {"images": len(entries), "polygons": n_polygons, "classes": len(names), "splits": splits, "names": how}


def yolo_seg(
    out: RunDirArg,
    output: Annotated[Path, typer.Option("-o", "--output", help="Folder to write.", show_default=False)],
    categories_file: Annotated[
        Path | None,
        typer.Option(
            "--categories-file", help="JSON with the category ids (as for `export coco`).", show_default=False
        ),
    ] = None,
    copy_images: Annotated[
        bool, typer.Option("--copy-images", help="Copy the images instead of linking to them (images in object "
                           "storage are always copied).")
    ] = False,
    progress: ProgressOpt = True,
) -> None:
    """Export a run's part masks as an Ultralytics YOLO segmentation dataset.

    Writes dataset.yaml, images/<split>/ (links to the RGB files, or
    copies) and labels/<split>/*.txt with one normalised polygon per line;
    splits come from the manifest's split column. See docs/exports.md.

    Examples:

        oval export yolo-seg runs/umd -o runs/umd/yolo

        yolo segment train data=runs/umd/yolo/dataset.yaml model=yolo11n-seg.pt
    """
    from tools.errors import usage_errors

    with usage_errors(RunError, FileExistsError, ValueError):
        s = export_yolo_seg(out, output, categories_file, copy_images, progress)
    typer.echo(
        f"wrote {s['images']} images, {s['polygons']} polygons, {s['classes']} classes "
        f"(splits {', '.join(s['splits']) or 'none'}) to {output}"
    )
