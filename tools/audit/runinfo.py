"""What OUT/run.json adds to the report (LLM requests, store hits, tokens, throughput, config, versions).

run.json is written by several parts of the pipeline and its keys grow; nothing here assumes a fixed
layout: scalars become one table, every nested object becomes its own table with dotted keys.
"""

from __future__ import annotations

import json
from typing import Any

from tools.audit.summary import Table

# Sections that describe the LLM side, shown first under this title when present.
LLM_KEYS = ("grounding", "llm", "prompt_store", "cache")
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
    return [[prefix, value if value is not None else "null"]]


def run_tables(run: dict[str, Any] | None) -> list[Table]:
    """Tables for run.json, LLM sections first; [] when the run has no run.json."""
    if not run:
        return []
    tables: list[Table] = []
    scalars = [[k, v if v is not None else "null"] for k, v in run.items() if not isinstance(v, dict | list)]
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
