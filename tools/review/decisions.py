"""The audit page's decisions.jsonl: one {item_id, task, decision, note, time} per line; the last line for
a record wins (the page writes one per record). accept keeps the record, reject rejects it, needs_fix keeps
it and says so in `review` (the page cannot draw a mask)."""

from __future__ import annotations

import json
from pathlib import Path

from storage.errors import InputError
from tools.review.apply import Key, Verdict
from tools.review.files import read_text

MAX_LINE = 64 * 1024
DECIDE = {"accept": "accepted", "reject": "rejected", "needs_fix": "needs_fix"}


def read_decisions(path: Path) -> dict[Key, Verdict]:
    out: dict[Key, Verdict] = {}
    for n, line in enumerate(read_text(path).splitlines(), 1):
        if not line.strip():
            continue
        where = f"{path} line {n}"
        if len(line) > MAX_LINE:
            raise InputError(f"{where}: longer than {MAX_LINE} characters")
        try:
            row = json.loads(line)
        except json.JSONDecodeError as exc:
            raise InputError(f"{where}: not valid JSON: {exc.msg}") from exc
        if not isinstance(row, dict):
            raise InputError(f"{where}: must be a JSON object")
        for field in ("item_id", "task", "decision"):
            if not isinstance(row.get(field), str) or not row[field]:
                raise InputError(f"{where}: '{field}' must be a non-empty string")
        if row["decision"] not in DECIDE:
            raise InputError(f"{where}: decision '{row['decision']}' is not one of: {', '.join(DECIDE)}")
        note, time = row.get("note"), row.get("time")
        if note is not None and not isinstance(note, str):
            raise InputError(f"{where}: 'note' must be a string")
        if time is not None and not isinstance(time, str):
            raise InputError(f"{where}: 'time' must be a string")
        out[(row["item_id"], row["task"])] = Verdict(DECIDE[row["decision"]], "decisions", time=time, note=note or None)
    return out
