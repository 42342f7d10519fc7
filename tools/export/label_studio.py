"""Label Studio export of a run: one task per record, its part mask and object box as a prediction.

Writes DIR/tasks.json (import it into a project) and DIR/label_config.xml (the project's labelling
config). The mask is a `brushlabels` result in Label Studio's own RLE (tools.export.label_studio_brush, Label Studio's
converter code); the box a `rectanglelabels` result in percent of the image. The task data carries the
item, task, object, part, the LLM's reasons, status and the quality score and flags (when the run has
them). Images are served by Label Studio's local-files storage: URLs `/data/local-files/?d=<path
relative to the document root>`; see docs/review.md for LOCAL_FILES_SERVING_ENABLED and
LOCAL_FILES_DOCUMENT_ROOT. An image in object storage keeps its URI (`s3://bucket/key`), which Label
Studio resolves through an S3 storage added to the project.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Annotated, Any
from urllib.parse import quote

import pyarrow as pa
import typer
from tqdm import tqdm

from schemas.record import RECORD_SCHEMA
from schemas.rle import decode_mask
from storage.atomic import atomic_write_text
from storage.errors import InputError, RunError
from storage.fs import is_uri
from storage.run_folder import read_records
from tools.export.label_studio_brush import encode
from tools.progress import ProgressOpt, RunDirArg

COLUMNS = [
    "item_id",
    "task",
    "status",
    "rgb_path",
    "image_width",
    "image_height",
    "object_label",
    "object_box",
    "object_reason",
    "part",
    "part_reason",
    "mask",
    "mask_score",
    "backends",
]
PART_FROM, BOX_FROM, IMAGE, REVIEW_FROM, NOTE_FROM = "part", "object", "image", "review", "note"
REVIEW_CHOICES = ("accept", "reject", "needs_fix")

LABEL_CONFIG = f"""<View>
  <Header value="$task: $object / $part (status $status, quality $quality $flags)"/>
  <Image name="{IMAGE}" value="$image" zoom="true" zoomControl="true"/>
  <BrushLabels name="{PART_FROM}" toName="{IMAGE}">
    <Label value="part" background="#22c55e"/>
  </BrushLabels>
  <RectangleLabels name="{BOX_FROM}" toName="{IMAGE}">
    <Label value="object" background="#f97316"/>
  </RectangleLabels>
  <Text name="reasons" value="$reasons"/>
  <Choices name="{REVIEW_FROM}" toName="{IMAGE}" choice="single" showInline="true">
    <Choice value="accept"/>
    <Choice value="reject"/>
    <Choice value="needs_fix"/>
  </Choices>
  <TextArea name="{NOTE_FROM}" toName="{IMAGE}" placeholder="note" maxSubmissions="1" editable="true"/>
</View>
"""


def _quality(table: pa.Table) -> tuple[list[float | None], list[list[str]]]:
    if "quality" not in table.column_names:
        return [None] * table.num_rows, [[] for _ in range(table.num_rows)]
    q = table.column("quality").to_pylist()
    return [x.get("score") if x else None for x in q], [list((x or {}).get("flags") or []) for x in q]


def _image_url(rgb_path: str, root: Path) -> str:
    if is_uri(rgb_path):  # an image in object storage: Label Studio signs it through the project's S3 storage
        return rgb_path
    path = Path(rgb_path).resolve()
    try:
        rel = path.relative_to(root)
    except ValueError as exc:
        raise InputError(f"image {rgb_path} is not under the document root {root}: pass --document-root") from exc
    return "/data/local-files/?d=" + quote(rel.as_posix())


def _box(box: list[float] | None, w: int, h: int) -> dict[str, Any] | None:
    if not box or not w or not h:
        return None
    x0, y0, x1, y1 = (float(v) for v in box)
    return {
        "x": 100.0 * x0 / w,
        "y": 100.0 * y0 / h,
        "width": 100.0 * (x1 - x0) / w,
        "height": 100.0 * (y1 - y0) / h,
        "rotation": 0,
        "rectanglelabels": ["object"],
    }


def task_of(rec: dict[str, Any], score: float | None, flags: list[str], root: Path) -> dict[str, Any]:
    """One Label Studio task (data + one prediction) for one record."""
    w, h = rec.get("image_width"), rec.get("image_height")
    said = (("object", rec.get("object_reason")), ("part", rec.get("part_reason")))
    reasons = "\n".join(f"{what}: {why}" for what, why in said if why)
    data = {
        IMAGE: _image_url(rec["rgb_path"], root),
        "item_id": rec["item_id"],
        "task": rec["task"],
        "object": rec.get("object_label") or "",
        "part": rec.get("part") or "",
        "status": rec.get("status"),
        "reasons": reasons or "(no reason given)",
        "quality": "" if score is None else round(float(score), 4),
        "flags": " ".join(flags),
    }
    result: list[dict[str, Any]] = []
    if rec.get("mask") is not None:
        mask = decode_mask(rec["mask"])
        mh, mw = mask.shape
        result.append(
            {
                "id": "part",
                "from_name": PART_FROM,
                "to_name": IMAGE,
                "type": "brushlabels",
                "origin": "prediction",
                "original_width": mw,
                "original_height": mh,
                "image_rotation": 0,
                "value": {"format": "rle", "rle": encode(mask), "brushlabels": ["part"]},
            }
        )
        w, h = w or mw, h or mh
    box = _box(rec.get("object_box"), w, h)
    if box is not None:
        result.append(
            {
                "id": "object",
                "from_name": BOX_FROM,
                "to_name": IMAGE,
                "type": "rectanglelabels",
                "original_width": w,
                "original_height": h,
                "image_rotation": 0,
                "value": box,
            }
        )
    seg = (rec.get("backends") or {}).get("segmenter") or "unknown"
    pred_score = score if score is not None else rec.get("mask_score")
    return {
        "data": data,
        "predictions": [
            {
                "model_version": f"oval:{seg}",
                "score": None if pred_score is None else float(pred_score),
                "result": result,
            }
        ],
    }


def select_rows(
    table: pa.Table, statuses: list[str], tasks: list[str], max_quality: float | None
) -> tuple[list[int], list[float | None], list[list[str]]]:
    scores, flags = _quality(table)
    if max_quality is not None and all(s is None for s in scores):
        raise InputError("--max-quality: the run's records carry no quality score")
    st, tk = table.column("status").to_pylist(), table.column("task").to_pylist()
    for name, wanted, present in (("status", statuses, set(st)), ("task", tasks, set(tk))):
        for value in wanted:
            if value not in present:
                raise InputError(f"no record has {name} '{value}'; the run's: {', '.join(sorted(present))}")
    keep = [
        i
        for i in range(table.num_rows)
        if (not statuses or st[i] in statuses)
        and (not tasks or tk[i] in tasks)
        and (max_quality is None or (scores[i] is not None and scores[i] <= max_quality))
    ]
    return keep, scores, flags


def export_label_studio(
    out_dir: str | Path,
    dest: Path,
    statuses: list[str] = (),  # type: ignore[assignment]
    tasks: list[str] = (),  # type: ignore[assignment]
    max_quality: float | None = None,
    document_root: Path | None = None,
    progress: bool = False,
) -> list[dict[str, Any]]:
    """Write DEST/tasks.json and DEST/label_config.xml; returns the tasks."""
    table = read_records(out_dir)  # every column: `quality` too, when the run has it
    for col in COLUMNS:
        if col not in table.column_names:
            table = table.append_column(col, pa.nulls(table.num_rows, RECORD_SCHEMA.field(col).type))
    keep, scores, flags = select_rows(table, list(statuses), list(tasks), max_quality)
    rows = table.select(COLUMNS).take(pa.array(keep, pa.int64())).to_pylist() if keep else []
    paths = [r["rgb_path"] for r in rows if r.get("rgb_path")]
    if len(paths) != len(rows):
        raise InputError("some selected records have no rgb_path: Label Studio needs an image per task")
    folders = [str(Path(p).resolve().parent) for p in paths if not is_uri(p)] or ["/"]
    root = (document_root or Path(os.path.commonpath(folders))).resolve()
    out = [
        task_of(r, scores[i], flags[i], root)
        for r, i in tqdm(list(zip(rows, keep, strict=True)), desc="export label-studio", disable=not progress)
    ]
    dest.mkdir(parents=True, exist_ok=True)
    atomic_write_text(dest / "tasks.json", json.dumps(out))
    atomic_write_text(dest / "label_config.xml", LABEL_CONFIG)
    atomic_write_text(
        dest / "serving.env",
        f"LOCAL_FILES_SERVING_ENABLED=true\nLOCAL_FILES_DOCUMENT_ROOT={root}\n",
    )
    return out


def label_studio(
    out: RunDirArg,
    output: Annotated[Path, typer.Option("-o", "--output", help="Folder to write.", show_default=False)],
    status: Annotated[
        list[str] | None, typer.Option("--status", "-s", help="Only records with this status (repeatable).")
    ] = None,
    max_quality: Annotated[
        float | None,
        typer.Option("--max-quality", help="Only records whose quality.score is at most Q.", show_default=False),
    ] = None,
    task: Annotated[list[str] | None, typer.Option("--task", "-t", help="Only this task (repeatable).")] = None,
    document_root: Annotated[
        Path | None,
        typer.Option(
            "--document-root",
            help="LOCAL_FILES_DOCUMENT_ROOT of the Label Studio server [default: the images' common folder].",
            show_default=False,
        ),
    ] = None,
    progress: ProgressOpt = True,
) -> None:
    """Label Studio tasks (part mask and object box as a prediction) and the labelling config.

    Writes OUTPUT/tasks.json, OUTPUT/label_config.xml and OUTPUT/serving.env
    (the local-files settings the server needs). Create a project with the
    config, add a local-files storage at the document root, import
    tasks.json; review, then export the project as JSON and bring it back
    with `oval import label-studio`. See docs/review.md.

    Examples:

        oval export label-studio runs/umd -o ls/ --max-quality 0.5

        oval export label-studio runs/umd -o ls-fails -s no_part -t cut
    """
    try:
        tasks = export_label_studio(out, output, status or [], task or [], max_quality, document_root, progress)
    except (RunError, InputError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from exc
    typer.echo(f"{output / 'tasks.json'}: {len(tasks)} tasks; config {output / 'label_config.xml'}")
