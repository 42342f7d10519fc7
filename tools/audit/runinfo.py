"""What OUT/run.json adds to the report (LLM requests, store hits, tokens, throughput, config, versions).

run.json is written by several parts of the pipeline and its keys grow; nothing here assumes a fixed
layout: scalars become one table, every nested object becomes its own table with dotted keys.
"""

from __future__ import annotations

import json
from typing import Any

from tools.audit.summary import Table

# Sections that describe the LLM side, shown first under this title when present.
LLM_KEYS = ("grounding_usage", "grounding", "llm", "prompt_store", "cache")
MAX_ROWS = 300


def _flatten(value: Any, prefix: str = "") -> list[list[Any]]:
    if isinstance(value, dict):
        rows: list[list[Any]] = []
        for k, v in value.items():
            rows.extend(_flatten(v, f"{prefix}.{k}" if prefix else str(k)))
        return rows
    if isinstance(value, list):
        text = json.dumps(value, ensure_ascii=False)
        return [[prefix, text if len(text) <= 300 else text[:297] + "..."]]
    return [[prefix, _scalar(value)]]


def _scalar(value: Any) -> Any:
    if value is None or isinstance(value, bool):
        return json.dumps(value)  # null, true, false: as run.json spells them
    return value


def run_tables(run: dict[str, Any] | None) -> list[Table]:
    """Tables for run.json, LLM sections first; [] when the run has no run.json."""
    if not run:
        return []
    tables: list[Table] = []
    scalars = [[k, _scalar(v)] for k, v in run.items() if not isinstance(v, dict | list)]
    lists = [row for k, v in run.items() if isinstance(v, list) for row in _flatten(v, k)]
    llm = [k for k in LLM_KEYS if isinstance(run.get(k), dict)]
    rest = [k for k, v in run.items() if isinstance(v, dict) and k not in llm]
    for key in llm:
        tables.append(_table(f"run-{key}", f"LLM: {key} (from run.json)", _flatten(run[key])))
    if scalars or lists:
        tables.append(_table("run-top", "Run (from run.json)", scalars + lists))
    for key in rest:
        tables.append(_table(f"run-{key}", f"{key} (from run.json)", _flatten(run[key])))
    return tables


def _table(key: str, title: str, rows: list[list[Any]]) -> Table:
    note = ""
    if len(rows) > MAX_ROWS:
        note = f"{len(rows) - MAX_ROWS} more rows in run.json"
        rows = rows[:MAX_ROWS]
    return Table(key, title, ["key", "value"], rows, note=note)


def find_by_status(run: dict[str, Any] | None) -> dict[str, int] | None:
    """The run's own count of records by status, wherever run.json keeps it (top level or one level down)."""
    if not run:
        return None
    for holder in [run, *(v for v in run.values() if isinstance(v, dict))]:
        for key in ("by_status", "records_by_status"):
            value = holder.get(key)
            if isinstance(value, dict) and all(isinstance(v, int) for v in value.values()):
                return value
    return None


def status_mismatch(run: dict[str, Any] | None, on_disk: dict[str, int]) -> str:
    """A warning when run.json's counts differ from the records on disk (a rerun, a crash, edited shards)."""
    said = find_by_status(run)
    if said is None or {k: v for k, v in said.items() if v} == {k: v for k, v in on_disk.items() if v}:
        return ""
    diff = ", ".join(
        f"{s} {said.get(s, 0)} vs {on_disk.get(s, 0)}"
        for s in sorted(set(said) | set(on_disk))
        if said.get(s, 0) != on_disk.get(s, 0)
    )
    return f"run.json's counts by status differ from the records on disk (run.json vs records: {diff})"
