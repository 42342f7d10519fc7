"""The report's summary tables, computed from the records themselves (run.json adds what they lack)."""

from __future__ import annotations

from collections import Counter, defaultdict
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from schemas.record import STAGES
from schemas.status import Status

# The columns the summary reads: a small slice of each record, cheap even for a large run.
SUMMARY_COLUMNS = [
    "item_id",
    "task",
    "status",
    "object_label",
    "part",
    "part_round",
    "parts_tried",
    "mask",
    "grasps",
    "stage_ms",
    "grounding_source",
    "prompt_keys",
]

NONE = "(none)"


@dataclass
class Table:
    """One summary table: a title, column names, rows of cells (str/int/float) and an optional note."""

    key: str
    title: str
    columns: list[str]
    rows: list[list[Any]] = field(default_factory=list)
    note: str = ""


def _status_order(statuses: set[str]) -> list[str]:
    known = [s.value for s in Status if s.value in statuses]
    return known + sorted(statuses - set(known))


def _pct(num: int, den: int) -> str:
    return f"{100.0 * num / den:.1f}%" if den else "-"


def summarize(table: pa.Table) -> list[Table]:
    """Every summary table of the report, in display order."""
    n = table.num_rows
    col = {
        name: table.column(name).to_pylist() for name in ("item_id", "task", "status", "object_label", "part")
    }
    rounds = table.column("part_round").to_pylist()
    # Masks and grasps are counted in Arrow: turning them into Python objects would dominate large runs.
    has_mask = table.column("mask").is_valid().to_numpy(zero_copy_only=False)
    n_grasps = pc.fill_null(pc.list_value_length(table.column("grasps")), 0).to_numpy(zero_copy_only=False)
    statuses = set(col["status"])
    order = _status_order(statuses)
    ok = Status.OK.value

    tables: list[Table] = []
    n_items = len(set(col["item_id"]))
    n_ok = sum(s == ok for s in col["status"])
    tables.append(
        Table(
            "overview",
            "Overview",
            ["figure", "value"],
            [
                ["records (item x task)", n],
                ["items", n_items],
                ["tasks", len(set(col["task"]))],
                ["records ok", f"{n_ok} ({_pct(n_ok, n)})"],
                ["records with a part mask", int(has_mask.sum())],
                ["grasps", int(n_grasps.sum())],
                ["records with >= 1 grasp", int((n_grasps > 0).sum())],
            ],
        )
    )

    by_status = Counter(col["status"])
    items_by_status: dict[str, set[str]] = defaultdict(set)
    for item, status in zip(col["item_id"], col["status"], strict=True):
        items_by_status[status].add(item)
    tables.append(
        Table(
            "status",
            "Records by status",
            ["status", "records", "share", "items"],
            [[s, by_status[s], _pct(by_status[s], n), len(items_by_status[s])] for s in order],
            note="an item counts under every status one of its tasks has",
        )
    )

    tables.append(_crosstab("task", "Records by task and status", col["task"], col["status"], order))
    objects = [o if o else NONE for o in col["object_label"]]
    tables.append(_crosstab("object", "Records by chosen object and status", objects, col["status"], order))

    parts: Counter[tuple[str, str, str]] = Counter()
    first: Counter[tuple[str, str, str]] = Counter()
    for obj, task, part, rnd in zip(objects, col["task"], col["part"], rounds, strict=True):
        if part:
            parts[(obj, task, part)] += 1
            first[(obj, task, part)] += rnd == 0
    tables.append(
        Table(
            "parts",
            "Parts chosen per (object, task)",
            ["object", "task", "part", "records", "first answer"],
            [[o, t, p, c, _pct(first[(o, t, p)], c)] for (o, t, p), c in sorted(parts.items())],
            note="'first answer': share of those records where the LLM's first part name segmented "
            "(the rest needed re-prompting)",
        )
    )

    tables.append(_failed_parts(objects, col["task"], col["part"], table.column("parts_tried").to_pylist()))
    tables.append(_grounding(table))
    tables.append(_stage_times(table))
    return tables


def _failed_parts(objects: list[str], tasks: list[str], parts: list[str | None], tried: list) -> Table:
    """Part names the segmenter found nothing for: the vocabulary a detector lacks, or a wrong LLM guess."""
    failed: Counter[tuple[str, str, str]] = Counter()
    rescued: Counter[tuple[str, str, str]] = Counter()
    for obj, task, part, names in zip(objects, tasks, parts, tried, strict=True):
        names = names or []
        misses = names[:-1] if part and names and names[-1] == part else names
        for name in misses:
            failed[(obj, task, name)] += 1
            rescued[(obj, task, name)] += bool(part)
    rows = [
        [o, t, p, c, rescued[(o, t, p)]] for (o, t, p), c in sorted(failed.items(), key=lambda kv: -kv[1])
    ]
    return Table(
        "failed_parts",
        "Part names that gave no mask",
        ["object", "task", "part name", "times", "then another name segmented"],
        rows,
        note="a name that never segments is worth a look: the segmenter may not know it",
    )


def _crosstab(key: str, title: str, values: list[str], statuses: list[str], order: list[str]) -> Table:
    counts: dict[str, Counter[str]] = defaultdict(Counter)
    for v, s in zip(values, statuses, strict=True):
        counts[v][s] += 1
    rows = []
    for v in sorted(counts, key=lambda x: (x == NONE, x)):
        total = sum(counts[v].values())
        rows.append([v, total, _pct(counts[v][Status.OK.value], total)] + [counts[v][s] for s in order])
    return Table(key, title, [key, "records", "ok %", *order], rows)


def _grounding(table: pa.Table) -> Table:
    sources = Counter(s if s else NONE for s in table.column("grounding_source").to_pylist())
    keys = table.column("prompt_keys").to_pylist()
    uses = sum(len(k) for k in keys if k)
    distinct = len({k for ks in keys if ks for k in ks})
    rows: list[list[Any]] = [[f"records decided by {src}", c] for src, c in sorted(sources.items())]
    rows.append(["prompt-store answers used (all records)", uses])
    rows.append(["distinct prompts (prompt-store keys)", distinct])
    rows.append(["answers per distinct prompt", f"{uses / distinct:.1f}" if distinct else "-"])
    return Table(
        "grounding",
        "Grounding (from the records)",
        ["figure", "value"],
        rows,
        note="prompts depend on names only: distinct prompts grow with the vocabulary, not the images",
    )


def _stage_times(table: pa.Table) -> Table:
    col = table.column("stage_ms")
    rows = []
    for stage in STAGES:
        if pa.types.is_struct(col.type) and col.type.get_field_index(stage) >= 0:
            values = pc.struct_field(col, stage).drop_null()
            ms = values.to_numpy(zero_copy_only=False).astype(np.float64)
        else:
            ms = np.zeros(0)
        if ms.size == 0:
            rows.append([stage, "-", "-", "-", "-"])
            continue
        p50, p95 = np.percentile(ms, [50, 95])
        rows.append([stage, f"{ms.sum() / 1000.0:.2f}", f"{ms.mean():.1f}", f"{p50:.1f}", f"{p95:.1f}"])
    return Table(
        "stage_ms",
        "Time per stage (from the records)",
        ["stage", "total s", "mean ms / record", "p50 ms", "p95 ms"],
        rows,
    )
