"""Reading a run from disk: the record shards under OUT/records/ and the summary OUT/run.json."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq


class RunError(ValueError):
    """The run directory is missing, empty or holds an unreadable file (the message names it)."""


def record_files(out_dir: Path) -> list[Path]:
    """The record shards of a run, sorted by name."""
    out_dir = Path(out_dir)
    if not out_dir.is_dir():
        raise RunError(f"run directory not found: {out_dir}")
    rec_dir = out_dir / "records"
    if not rec_dir.is_dir():
        raise RunError(f"{out_dir} has no records/ directory: is it the output of `oval label`?")
    # A dot-file is a shard still being written (or left by a killed run): never a record.
    files = sorted(p for p in rec_dir.glob("*.parquet") if not p.name.startswith("."))
    if not files:
        raise RunError(f"{rec_dir} holds no .parquet record shards")
    return files


def load_records(out_dir: Path, columns: list[str] | None = None) -> pa.Table:
    """All records of a run as one table (shards written by different versions are merged by name).

    `columns` restricts what is read; a column a shard lacks comes back as nulls.
    """
    tables = []
    for path in record_files(out_dir):
        try:
            schema = pq.read_schema(path)
            cols = None if columns is None else [c for c in columns if c in schema.names]
            table = pq.read_table(path, columns=cols)
        except (pa.ArrowInvalid, OSError) as exc:
            raise RunError(f"record shard {path} cannot be read: {exc}") from exc
        for col in ("item_id", "task", "status"):
            if (columns is None or col in columns) and col not in table.column_names:
                raise RunError(f"record shard {path} has no '{col}' column")
        tables.append(table)
    table = pa.concat_tables(tables, promote_options="default")
    if columns is not None:
        for col in columns:
            if col not in table.column_names:
                table = table.append_column(col, pa.nulls(table.num_rows))
        table = table.select(columns)
    return table


def load_run_json(out_dir: Path) -> dict[str, Any] | None:
    """OUT/run.json as a dict, or None when the run has none (an interrupted run)."""
    path = Path(out_dir) / "run.json"
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise RunError(f"{path} is not valid JSON: line {exc.lineno}: {exc.msg}") from exc
    if not isinstance(data, dict):
        raise RunError(f"{path} must hold a JSON object, found {type(data).__name__}")
    return data
