"""How good were a run's pseudo-labels: the run's masks scored against a reviewed copy of it.

`oval import ... --run OUT -o REVIEWED` writes REVIEWED, where a reviewer accepted, corrected or rejected
records. Here the reviewed masks are the truth: for every reviewed record (a `review.decision`),
accepted and corrected records score OUT's mask against REVIEWED's (weighted F-measure and IoU; an
accepted mask scores 1 by construction), and a rejected one is a pseudo-label the reviewer threw away.
Unreviewed and needs-fix records are counted, never scored.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from schemas.rle import decode_mask
from storage.errors import RunError
from storage.run_folder import read_records
from tools.score.report import Report
from tools.score.wfb import wfb

COLUMNS = ["item_id", "task", "status", "mask"]
SCORED = ("accepted", "corrected")
DECISIONS = ("accepted", "corrected", "rejected", "needs_fix")


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    union = np.count_nonzero(a | b)
    return 1.0 if union == 0 else float(np.count_nonzero(a & b)) / union


def _mask(rle: Any, shape: tuple[int, int] | None = None) -> np.ndarray | None:
    if rle is None:
        return None if shape is None else np.zeros(shape, bool)
    return decode_mask(rle).astype(bool)


def compare(out: Path, reviewed: Path, advance: Callable[[int], Any] | None = None) -> list[dict[str, Any]]:
    """One row per reviewed record: its decision and, when the truth has a mask, IoU and WFb of OUT's."""
    run = {(r["item_id"], r["task"]): r for r in read_records(out, COLUMNS, skip_bad=True).to_pylist()}
    truth = read_records(reviewed, [*COLUMNS, "review"], skip_bad=True).to_pylist()
    rows = []
    for t in truth:
        decision = (t.get("review") or {}).get("decision")
        if decision is None:
            continue
        key = (t["item_id"], t["task"])
        if key not in run:
            raise RunError(f"{reviewed} has the record {key} that {out} lacks: is it a review of that run?")
        row: dict[str, Any] = {"item_id": key[0], "task": key[1], "decision": decision, "iou": None, "wfb": None}
        true = _mask(t["mask"])
        if decision in SCORED and true is not None and true.any():
            pred = _mask(run[key]["mask"], true.shape)
            if pred.shape != true.shape:
                raise RunError(f"record {key}: mask {pred.shape} in {out} but {true.shape} in {reviewed}")
            row["iou"], row["wfb"] = _iou(pred, true), wfb(pred.astype(np.float64), true)
        rows.append(row)
        if advance is not None:
            advance(1)
    return rows


def _mean(values: list[float]) -> float | None:
    return float(np.mean(values)) if values else None


def review_report(out: Path, reviewed: Path, advance: Callable[[int], Any] | None = None) -> Report:
    rows = compare(out, reviewed, advance)
    by_task: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for r in rows:
        by_task[r["task"]].append(r)
    columns = ["task", "reviewed", *DECISIONS, "kept share", "mean IoU", "mean WFb"]
    table = []
    data: dict[str, Any] = {"out": str(out), "reviewed": str(reviewed), "tasks": {}}
    for task, group in [*sorted(by_task.items()), ("all", rows)]:
        counts = {d: sum(1 for r in group if r["decision"] == d) for d in DECISIONS}
        judged = counts["accepted"] + counts["corrected"] + counts["rejected"]
        kept = (counts["accepted"] + counts["corrected"]) / judged if judged else None
        ious = [r["iou"] for r in group if r["iou"] is not None]
        wfbs = [r["wfb"] for r in group if r["wfb"] is not None]
        table.append([task, len(group), *counts.values(), kept, _mean(ious), _mean(wfbs)])
        data["tasks"][task] = {"reviewed": len(group), **counts, "kept_share": kept,
                               "mean_iou": _mean(ious), "mean_wfb": _mean(wfbs)}
    notes = [
        "truth = the reviewed run's masks; accepted and corrected records are scored, rejected ones are "
        "pseudo-labels the reviewer threw away (kept share = (accepted + corrected) / (those + rejected))",
        "needs_fix and unreviewed records are counted but not scored",
    ]
    if not rows:
        notes.append(f"{reviewed} holds no reviewed record (no review.decision): nothing was scored")
    return Report(f"pseudo-labels of {out} against the review {reviewed}", columns, table, notes, data)
