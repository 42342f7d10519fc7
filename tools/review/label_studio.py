"""A Label Studio project export (JSON, "exportType=JSON") back into a run.

Each task carries `data.item_id` and `data.task` (written by `oval export label-studio`). Its latest
annotation that was not cancelled decides: the choice `reject` rejects; brush strokes of the `part` label
(merged) give the reviewed mask (equal to the record's: accepted; different: corrected); `accept` without
strokes accepts; `needs_fix` without strokes keeps the record and says so; an annotation with neither
strokes nor a choice deleted the mask, so it rejects. A task without annotations is unreviewed.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from storage.errors import InputError
from tools.export.label_studio import NOTE_FROM, PART_FROM, REVIEW_FROM
from tools.export.label_studio_brush import decode
from tools.review.apply import Key, Verdict
from tools.review.files import read_json

SOURCE = "label-studio"


def _annotator(ann: dict[str, Any]) -> str | None:
    who = ann.get("completed_by")
    if isinstance(who, dict):
        who = who.get("email") or who.get("username") or who.get("id")
    return None if who is None else str(who)


def _latest(anns: list[Any], where: str) -> dict[str, Any] | None:
    live = []
    for n, a in enumerate(anns):
        if not isinstance(a, dict) or not isinstance(a.get("result", []), list):
            raise InputError(f"{where}: annotations[{n}] must be an object with a 'result' list")
        if not a.get("was_cancelled"):
            live.append(a)
    if not live:
        return None
    return max(live, key=lambda a: (str(a.get("updated_at") or a.get("created_at") or ""), a.get("id") or 0))


def verdict_of(task: dict[str, Any], where: str) -> Verdict | None:
    ann = _latest(task.get("annotations") or [], where)
    if ann is None:
        return None
    choice, notes, mask = None, [], None
    for n, r in enumerate(ann.get("result") or []):
        if not isinstance(r, dict) or not isinstance(r.get("value"), dict):
            continue
        rwhere = f"{where}: annotation {ann.get('id')} result[{n}]"
        value = r["value"]
        if r.get("from_name") == REVIEW_FROM and r.get("type") == "choices":
            picked = value.get("choices") or []
            choice = picked[0] if picked else None
        elif r.get("from_name") == NOTE_FROM and r.get("type") == "textarea":
            notes += [str(t) for t in value.get("text") or []]
        elif r.get("from_name") == PART_FROM and r.get("type") == "brushlabels":
            if value.get("format", "rle") != "rle" or "rle" not in value:
                raise InputError(f"{rwhere}: brush result without an 'rle' value")
            h, w = r.get("original_height"), r.get("original_width")
            if not isinstance(h, int) or not isinstance(w, int):
                raise InputError(f"{rwhere}: original_width/original_height must be ints")
            m = decode(value["rle"], h, w, rwhere)
            mask = m if mask is None else (mask | m if mask.shape == m.shape else _size_error(rwhere))
    note = "; ".join(n for n in notes if n) or None
    common = {"source": SOURCE, "annotator": _annotator(ann), "note": note}
    common["time"] = str(ann.get("updated_at") or ann.get("created_at") or "") or None
    if choice == "reject":
        return Verdict("rejected", **common)
    if mask is not None:
        return Verdict("corrected", mask=mask, **common)
    if choice == "accept":
        return Verdict("accepted", **common)
    if choice == "needs_fix":
        return Verdict("needs_fix", **common)
    return Verdict("rejected", **{**common, "note": note or "the annotation has no part mask"})


def _size_error(where: str) -> np.ndarray:
    raise InputError(f"{where}: brush strokes of one annotation differ in image size")


def read_label_studio(path: Path) -> dict[Key, Verdict]:
    data = read_json(path)
    if not isinstance(data, list):
        raise InputError(f"{path}: a Label Studio JSON export is a list of tasks")
    out: dict[Key, Verdict] = {}
    for n, task in enumerate(data):
        where = f"{path}: task {n}" + (f" (id {task.get('id')})" if isinstance(task, dict) else "")
        if not isinstance(task, dict) or not isinstance(task.get("data"), dict):
            raise InputError(f"{where}: a task must be an object with 'data'")
        item, name = task["data"].get("item_id"), task["data"].get("task")
        if not isinstance(item, str) or not isinstance(name, str):
            raise InputError(f"{where}: data.item_id and data.task are needed (tasks from `oval export label-studio`)")
        v = verdict_of(task, where)
        if v is not None:
            out[(item, name)] = v
    return out
