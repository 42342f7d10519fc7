"""Writing a reviewed run: OUT's records with each review's verdict applied, into a new run folder.

A corrected mask replaces the record's (status `ok`, mask_score 1: a person drew it); a "correction" equal
to the record's mask is an acceptance, and an empty one a rejection; a rejected record gets status
`rejected` and loses its mask and grasps (it is no label any more; OUT still holds them); accepted,
needs-fix and unreviewed records keep their status and mask. Every record gets a `review` struct saying
what decided. A corrected record's grasps were planned on the old mask: they are dropped, and planned
anew on the reviewer's mask when `regrasp` is given (tools/regrasp.py: the run's grasp backend).
"""

from __future__ import annotations

import datetime as dt
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from schemas.record import RECORD_SCHEMA
from schemas.rle import decode_mask, encode_mask
from schemas.status import Status
from storage.errors import InputError, RunError
from storage.run_folder import RunFolder, load_run_json, read_records, write_run_json, write_shard

SHARD_ROWS = 20_000
Key = tuple[str, str]


@dataclass
class Verdict:
    """One review of one record. `decision`: accepted | rejected | corrected | needs_fix."""

    decision: str
    source: str  # "label-studio", "coco:<file name>", "decisions"
    mask: np.ndarray | None = None  # the reviewer's mask (HxW bool), when they gave one
    annotator: str | None = None
    time: str | None = None
    note: str | None = None


DECISIONS = ("accepted", "rejected", "corrected", "needs_fix")


def check_target(run: Path, reviewed: Path) -> None:
    """REVIEWED must be a new (or empty) folder that is not OUT and not inside it."""
    run_r, rev_r = run.resolve(), reviewed.resolve()
    if rev_r == run_r or run_r in rev_r.parents:
        raise RunError(f"-o {reviewed} is the run {run} or inside it: write the reviewed run elsewhere")
    if rev_r.exists() and (not rev_r.is_dir() or any(rev_r.iterdir())):
        raise RunError(f"-o {reviewed} exists and is not an empty folder: choose a new one")


def load_run(run: Path) -> pa.Table:
    """Every column of the record schema (missing ones as nulls, e.g. `review` in a run before reviews)."""
    return read_records(run, list(RECORD_SCHEMA.names))


def keys_of(table: pa.Table) -> list[Key]:
    return list(zip(table.column("item_id").to_pylist(), table.column("task").to_pylist(), strict=True))


def same_mask(mask: np.ndarray, rle: dict[str, Any] | None) -> bool:
    if rle is None:
        return not mask.any()
    old = decode_mask(rle)
    return old.shape == mask.shape and bool(np.array_equal(old, mask))


def _share(n: int, d: int) -> float | None:
    return round(n / d, 4) if d else None


def write_reviewed(run: Path, reviewed: Path, table: pa.Table, verdicts: dict[Key, Verdict], what: str,
                   regrasp: Callable[[list[dict[str, Any]]], None] | None = None) -> dict:
    """Write REVIEWED from OUT's `table` and the verdicts; returns the review summary put into run.json.
    `regrasp` plans grasps on the corrected masks (in place, on record dicts); without it they have none."""
    check_target(run, reviewed)
    keys = keys_of(table)
    known = set(keys)
    unknown = [k for k in verdicts if k not in known]
    if unknown:
        item, task = unknown[0]
        raise InputError(f"{len(unknown)} reviewed records are not in {run}, e.g. item_id {item!r} task {task!r}")
    masks = table.column("mask").to_pylist()
    status = table.column("status").to_pylist()
    errors = table.column("error").to_pylist()
    scores = table.column("mask_score").to_pylist()
    grasps = table.column("grasps").to_pylist()
    frames = table.column("grasp_frame").to_pylist()
    world = table.column("world_from_camera").to_pylist()
    corrected: list[int] = []  # rows whose mask the review replaced: their old grasps are stale
    sizes = list(zip(table.column("image_height").to_pylist(), table.column("image_width").to_pylist(), strict=True))
    review: list[dict[str, Any]] = []
    counts: Counter = Counter()
    ious: list[float] = []  # the run's mask against the reviewer's, for every corrected record
    for i, key in enumerate(keys):
        v = verdicts.get(key)
        if v is None:
            review.append({"source": "none", "decision": None, "annotator": None, "time": None, "note": None})
            counts["unreviewed"] += 1
            continue
        decision = v.decision
        if decision == "corrected":
            assert v.mask is not None
            h, w = sizes[i]
            if h is not None and w is not None and v.mask.shape != (h, w):
                raise InputError(
                    f"{v.source}: the mask for item_id {key[0]!r} task {key[1]!r} is "
                    f"{v.mask.shape[1]}x{v.mask.shape[0]}, the image {w}x{h}"
                )
            if same_mask(v.mask, masks[i]):
                decision = "accepted"
            elif not v.mask.any():
                decision = "rejected"
            else:
                old = decode_mask(masks[i]) if masks[i] is not None else np.zeros_like(v.mask)
                union = np.logical_or(old, v.mask).sum()
                ious.append(float(np.logical_and(old, v.mask).sum() / union) if union else 1.0)
                masks[i], status[i], errors[i], scores[i] = encode_mask(v.mask), Status.OK.value, None, 1.0
                grasps[i], frames[i], world[i] = [], None, None
                corrected.append(i)
        if decision == "rejected":  # no longer a label: no exporter or scorer may take its mask or grasps
            status[i], masks[i], scores[i], grasps[i] = Status.REJECTED.value, None, None, []
            errors[i] = f"rejected in review ({v.source})" + (f": {v.note}" if v.note else "")
        counts[decision] += 1
        review.append(
            {"source": v.source, "decision": decision, "annotator": v.annotator, "time": v.time, "note": v.note}
        )
    if regrasp is not None and corrected:
        rows = table.take(corrected).to_pylist()
        for row, i in zip(rows, corrected, strict=True):
            row["mask"] = masks[i]
        regrasp(rows)
        for row, i in zip(rows, corrected, strict=True):
            grasps[i], frames[i], world[i] = row["grasps"], row["grasp_frame"], row["world_from_camera"]
            status[i], errors[i] = row["status"], row["error"]
    out = table
    for name, values in (
        ("mask", masks),
        ("status", status),
        ("error", errors),
        ("mask_score", scores),
        ("grasps", grasps),
        ("grasp_frame", frames),
        ("world_from_camera", world),
        ("review", review),
    ):
        col = RECORD_SCHEMA.field(name)
        out = out.set_column(out.schema.get_field_index(name), col, pa.array(values, col.type))
    reviewed.mkdir(parents=True, exist_ok=True)
    for start in range(0, max(out.num_rows, 1), SHARD_ROWS):
        write_shard(reviewed, out.slice(start, SHARD_ROWS))
    summary = {
        "source": what,
        "run": str(run.resolve()),
        "time": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "counts": {d: counts.get(d, 0) for d in (*DECISIONS, "unreviewed")},
        # How good were the pseudo-labels, as far as this review saw them.
        "reviewed": sum(counts.get(d, 0) for d in DECISIONS),
        "accepted_share": _share(counts.get("accepted", 0), sum(counts.get(d, 0) for d in DECISIONS)),
        "corrected_mean_iou": round(float(np.mean(ious)), 4) if ious else None,
        # The corrected records' grasps: planned anew on the reviewer's masks, or dropped.
        "regrasped": len(corrected) if regrasp is not None else 0,
    }
    run_json = load_run_json(run) or {}
    run_json["review"] = summary
    run_json["records"] = out.num_rows
    run_json["records_by_status"] = dict(Counter(status))
    write_run_json(reviewed, run_json)
    assert RunFolder(reviewed).run_json.is_file()
    return summary
