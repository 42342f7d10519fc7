"""COCO export of a run: one image per item, one instance per record with a part mask (RLE + box).

Categories are the tasks (default) or the part names. Masks stay in the records' compressed RLE, so
`pycocotools.coco.COCO(path).annToMask(ann)` gives back exactly the record's mask. Only images with at
least one instance are listed: a failed record is not a negative label.
"""

from __future__ import annotations

import datetime as dt
import json
import os
from collections import Counter
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any

import pyarrow as pa
import pyarrow.compute as pc
import typer
from pycocotools import mask as mask_utils
from tqdm import tqdm

from storage.atomic import atomic_write_text
from storage.errors import RunError
from storage.run_folder import read_records

COLUMNS = [
    "item_id",
    "task",
    "status",
    "rgb_path",
    "image_width",
    "image_height",
    "object_label",
    "object_box",
    "part",
    "mask",
    "mask_score",
]


class CategoryMode(StrEnum):
    TASK = "task"
    PART = "part"


def _rle(mask: dict[str, Any]) -> dict[str, Any]:
    counts = mask["counts"]
    return {
        "size": [int(v) for v in mask["size"]],
        "counts": counts.encode("ascii") if isinstance(counts, str) else counts,
    }


def _rows(table: pa.Table) -> list[dict[str, Any]]:
    """The exported columns as dicts sorted by (item_id, task), read column by column (cheaper than rows)."""
    cols = {c: table.column(c).to_pylist() for c in COLUMNS if c != "mask"}
    mask = table.column("mask")
    if pa.types.is_struct(mask.type):
        valid = mask.is_valid().to_pylist()
        sizes = pc.struct_field(mask, "size").to_pylist()
        counts = pc.struct_field(mask, "counts").to_pylist()
        masks = [
            {"size": sz, "counts": ct} if ok else None
            for ok, sz, ct in zip(valid, sizes, counts, strict=True)
        ]
    else:  # every shard lacks the column
        masks = [None] * table.num_rows
    rows = [{c: cols[c][i] for c in cols} | {"mask": masks[i]} for i in range(table.num_rows)]
    rows.sort(key=lambda r: (r["item_id"], r["task"]))
    return rows


def _areas(rles: list[dict[str, Any]]) -> list[int]:
    # pycocotools' batched area() builds a uint8 array from the batch length (overflows past 255 with
    # numpy 2), so batches stay at 255.
    out: list[int] = []
    for k in range(0, len(rles), 255):
        out.extend(int(a) for a in mask_utils.area(rles[k : k + 255]))
    return out


def _xywh(box: list[float] | None) -> list[float] | None:
    if box is None:
        return None
    x0, y0, x1, y1 = (float(v) for v in box)
    return [x0, y0, x1 - x0, y1 - y0]


def _file_name(rgb_path: str, image_root: Path | None, where: str) -> str:
    if image_root is None:
        return rgb_path
    rel = os.path.relpath(Path(rgb_path).resolve(), Path(image_root).resolve())
    if rel.startswith(".."):
        raise ValueError(f"{where}: image {rgb_path} is not under --image-root {image_root}")
    return Path(rel).as_posix()


def coco_dataset(
    table: pa.Table,
    categories: CategoryMode | str = CategoryMode.TASK,
    progress: bool = False,
    image_root: Path | None = None,
) -> dict:
    """The COCO dict of a records table; file names relative to `image_root` when given."""
    mode = CategoryMode(categories)
    rows = _rows(table)
    with_mask = [r for r in rows if r["mask"] is not None]
    skipped = Counter(r["status"] for r in rows if r["mask"] is None)
    for r in with_mask:
        if mode is CategoryMode.PART and not r["part"]:
            raise ValueError(f"record ({r['item_id']}, {r['task']}) has a mask but no part name")
    names = sorted({r["task"] if mode is CategoryMode.TASK else r["part"] for r in with_mask})
    cat_id = {name: i + 1 for i, name in enumerate(names)}
    images: dict[str, dict[str, Any]] = {}
    annotations = []
    # Areas and boxes for every mask in one pycocotools call each (per-mask calls dominate large runs).
    rles = [_rle(r["mask"]) for r in with_mask]
    areas = _areas(rles)
    boxes = mask_utils.toBbox(rles).tolist() if rles else []
    for i, r in enumerate(tqdm(with_mask, desc="export coco", unit="rec", disable=not progress)):
        h, w = (int(v) for v in r["mask"]["size"])
        where = f"record ({r['item_id']}, {r['task']})"
        if r["image_height"] is not None and (r["image_height"], r["image_width"]) != (h, w):
            raise ValueError(
                f"{where}: mask is {w}x{h} but the image is {r['image_width']}x{r['image_height']}"
            )
        rle, area = rles[i], int(areas[i])
        if area == 0:
            skipped["empty_mask"] += 1
            continue
        img = images.get(r["item_id"])
        if img is None:
            img = images[r["item_id"]] = {
                "id": len(images) + 1,
                "file_name": _file_name(r["rgb_path"], image_root, where),
                "width": w,
                "height": h,
                "item_id": r["item_id"],
            }
        elif (img["height"], img["width"]) != (h, w):
            raise ValueError(
                f"{where}: mask is {w}x{h}, another record of this item is {img['width']}x{img['height']}"
            )
        annotations.append(
            {
                "id": len(annotations) + 1,
                "image_id": img["id"],
                "category_id": cat_id[r["task"] if mode is CategoryMode.TASK else r["part"]],
                "segmentation": {"size": [h, w], "counts": rle["counts"].decode("ascii")},
                "area": area,
                "bbox": boxes[i],
                "iscrowd": 0,
                "score": r["mask_score"],
                "task": r["task"],
                "object": r["object_label"],
                "part": r["part"],
                "status": r["status"],
                "object_bbox": _xywh(r["object_box"]),
            }
        )
    return {
        "info": {
            "description": "oval-prompt affordance labels",
            "date_created": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
            "categories_are": mode.value,
            "records": len(rows),
            "records_without_mask": dict(sorted(skipped.items())),
        },
        "licenses": [],
        "images": list(images.values()),
        "annotations": annotations,
        "categories": [
            {"id": i, "name": name, "supercategory": "affordance" if mode is CategoryMode.TASK else "part"}
            for name, i in cat_id.items()
        ],
    }


def export_coco(
    out_dir: Path,
    out_path: Path,
    categories: CategoryMode | str = "task",
    progress: bool = False,
    image_root: Path | None = None,
) -> dict:
    """Write the COCO json of the run in `out_dir` to `out_path`; returns the dataset dict."""
    data = coco_dataset(read_records(Path(out_dir), COLUMNS, skip_bad=True), categories, progress, image_root)
    atomic_write_text(Path(out_path), json.dumps(data))
    return data


def coco(
    out: Annotated[
        Path, typer.Argument(help="The run directory (the -o of `oval label`).", show_default=False)
    ],
    output: Annotated[Path, typer.Option("-o", "--output", help="COCO json to write.", show_default=False)],
    categories: Annotated[
        CategoryMode,
        typer.Option("--categories", "-c", help="Category per instance: the task or the part name."),
    ] = CategoryMode.TASK,
    image_root: Annotated[
        Path | None,
        typer.Option(
            "--image-root",
            help="Write file_name relative to this folder (e.g. the dataset root).",
            show_default=False,
        ),
    ] = None,
    progress: Annotated[bool, typer.Option("--progress/--no-progress", help="Show a progress bar.")] = True,
) -> None:
    """Export a run's part masks as COCO instances (RLE masks, boxes).

    One image per item; categories are the tasks (default) or the part
    names. Each instance also carries task, object, part, status, the
    mask score and the chosen object's box. Records without a mask are
    counted in info.records_without_mask and left out.

    Examples:

        oval export coco runs/umd -o runs/umd/coco.json

        oval export coco runs/umd -o parts.json --categories part

        oval export coco runs/umd -o coco.json --image-root /data/umd
    """
    try:
        data = export_coco(out, output, categories, progress, image_root)
    except (RunError, ValueError) as exc:
        typer.echo(f"oval export coco: {exc}", err=True)
        raise typer.Exit(2) from exc
    typer.echo(
        f"{output}: {len(data['annotations'])} instances on {len(data['images'])} images, "
        f"{len(data['categories'])} categories ({data['info']['categories_are']})"
    )
