"""The layout of a run folder (the OUT of `oval label`) and reading and writing what it holds.

    OUT/
      records/shard-<32 hex>.parquet   the records (schemas.record.RECORD_SCHEMA), one file per written batch
      records/.shard-....tmp           a shard being written (never a record; removed by the next run)
      run.json                         the run summary (config, backends, versions, counts)
      .lock                            held (flock) by the one `oval label` writing this folder
      prompt-store/                    the per-run prompt store, when the run keeps one there

Every reader of a run (pipeline resume, score, audit, export) goes through this module.
"""

from __future__ import annotations

import json
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from schemas.record import RECORD_SCHEMA
from storage.atomic import atomic_write, atomic_write_text, is_temp
from storage.errors import RunError

RECORDS_DIR = "records"
RUN_JSON = "run.json"
LOCK_FILE = ".lock"
PROMPT_STORE_DIR = "prompt-store"
SHARD_PREFIX = "shard-"
SHARD_GLOB = f"{SHARD_PREFIX}*.parquet"
KEY_COLUMNS = ("item_id", "task")
REQUIRED_COLUMNS = ("item_id", "task", "status")


@dataclass(frozen=True)
class RunFolder:
    """Where each part of a run lives; no I/O until asked."""

    root: Path

    def __init__(self, root: str | Path):
        object.__setattr__(self, "root", Path(root))

    @property
    def records(self) -> Path:
        return self.root / RECORDS_DIR

    @property
    def run_json(self) -> Path:
        return self.root / RUN_JSON

    @property
    def lock(self) -> Path:
        return self.root / LOCK_FILE

    @property
    def prompt_store(self) -> Path:
        return self.root / PROMPT_STORE_DIR

    def new_shard_path(self) -> Path:
        return self.records / f"{SHARD_PREFIX}{uuid.uuid4().hex}.parquet"

    def shard_paths(self) -> list[Path]:
        """The record shards, sorted by name (temp files never match)."""
        if not self.records.is_dir():
            return []
        return sorted(p for p in self.records.glob(SHARD_GLOB) if not is_temp(p))

    def remove_temp_files(self) -> int:
        """Temp files left by a killed run are never records; remove them."""
        if not self.records.is_dir():
            return 0
        n = 0
        for p in self.records.iterdir():
            if p.name.startswith("."):
                p.unlink(missing_ok=True)
                n += 1
        return n


def write_shard(out: str | Path, table: pa.Table) -> Path:
    """One shard, whole on disk or absent."""
    folder = RunFolder(out)
    folder.records.mkdir(parents=True, exist_ok=True)
    typed = table.cast(RECORD_SCHEMA)
    return atomic_write(folder.new_shard_path(), lambda fh: pq.write_table(typed, fh))


def _null_column(name: str, n: int) -> pa.Array:
    if name in RECORD_SCHEMA.names:
        return pa.nulls(n, RECORD_SCHEMA.field(name).type)
    return pa.nulls(n)


def _empty(columns: list[str] | None) -> pa.Table:
    if columns is None:
        return RECORD_SCHEMA.empty_table()
    return pa.table({c: _null_column(c, 0) for c in columns})


def read_records(
    out: str | Path,
    columns: list[str] | None = None,
    *,
    must_exist: bool = True,
    required: tuple[str, ...] = REQUIRED_COLUMNS,
) -> pa.Table:
    """Every record of a run as one table; shards written by different versions are merged by column name.

    `columns` restricts what is read (a column a shard lacks comes back as nulls); a shard lacking one of
    `required` (among those asked for) is an error naming it. With `must_exist` (readers of a finished run)
    a missing folder or one without shards is a RunError; without it (a run starting or resuming) the
    answer is an empty table.
    """
    folder = RunFolder(out)
    if must_exist:
        if not folder.root.is_dir():
            raise RunError(f"run directory not found: {folder.root}")
        if not folder.records.is_dir():
            raise RunError(f"{folder.root} has no {RECORDS_DIR}/ directory: is it the output of `oval label`?")
    paths = folder.shard_paths()
    if not paths:
        if must_exist:
            raise RunError(f"{folder.records} holds no .parquet record shards ({SHARD_GLOB})")
        return _empty(columns)
    tables = []
    for path in paths:
        try:
            names = pq.read_schema(path).names
            cols = None if columns is None else [c for c in columns if c in names]
            table = pq.read_table(path, columns=cols)
        except (pa.ArrowException, OSError) as exc:
            raise RunError(f"record shard {path} cannot be read: {exc}") from exc
        for col in required:
            if (columns is None or col in columns) and col not in table.column_names:
                raise RunError(f"record shard {path} has no '{col}' column")
        tables.append(table)
    table = pa.concat_tables(tables, promote_options="default")
    if columns is not None:
        for col in columns:
            if col not in table.column_names:
                table = table.append_column(col, _null_column(col, table.num_rows))
        table = table.select(columns)
    return table


def written_keys(out: str | Path) -> set[tuple[str, str]]:
    """(item_id, task) of every record on disk (empty for a new run)."""
    table = read_records(out, list(KEY_COLUMNS), must_exist=False)
    return set(zip(table.column("item_id").to_pylist(), table.column("task").to_pylist(), strict=True))


def load_run_json(out: str | Path) -> dict[str, Any] | None:
    """OUT/run.json as a dict, or None when the run has none (an interrupted run)."""
    path = RunFolder(out).run_json
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise RunError(f"{path} is not valid JSON: line {exc.lineno}: {exc.msg}") from exc
    except (OSError, UnicodeDecodeError) as exc:
        raise RunError(f"{path} cannot be read: {exc}") from exc
    if not isinstance(data, dict):
        raise RunError(f"{path} must hold a JSON object, found {type(data).__name__}")
    return data


def write_run_json(out: str | Path, summary: dict[str, Any]) -> Path:
    return atomic_write_text(RunFolder(out).run_json, json.dumps(summary, indent=2, sort_keys=True, default=str))
