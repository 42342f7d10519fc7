"""The records on disk: atomic shard writes, and what has been written already (for --resume)."""

from __future__ import annotations

import os
import uuid
from pathlib import Path

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.dataset as pads
import pyarrow.parquet as pq

from schemas.record import RECORD_SCHEMA
from schemas.status import Status

RECORDS_DIR = "records"
SHARD_GLOB = "shard-*.parquet"


def records_dir(out: Path) -> Path:
    return Path(out) / RECORDS_DIR


def shard_paths(out: Path) -> list[Path]:
    return sorted(records_dir(out).glob(SHARD_GLOB))


def finalize(table: pa.Table) -> pa.Table:
    """A record that went through every stage still `pending` is `ok`."""
    status = table.column("status")
    done = pc.if_else(pc.equal(status, Status.PENDING.value), Status.OK.value, status)
    return table.set_column(table.schema.get_field_index("status"), RECORD_SCHEMA.field("status"), done)


def write_shard(out: Path, table: pa.Table) -> Path:
    """Write a shard so that it is either whole on disk or absent: temp file, fsync, rename."""
    folder = records_dir(out)
    folder.mkdir(parents=True, exist_ok=True)
    name = f"shard-{uuid.uuid4().hex}.parquet"
    tmp = folder / f".tmp-{name}"
    with open(tmp, "wb") as fh:
        pq.write_table(table.cast(RECORD_SCHEMA), fh)
        fh.flush()
        os.fsync(fh.fileno())
    final = folder / name
    os.replace(tmp, final)
    dir_fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)
    return final


def remove_partial_shards(out: Path) -> int:
    """Temp files left by a killed run are never records; remove them."""
    n = 0
    for tmp in records_dir(out).glob(".tmp-*"):
        tmp.unlink(missing_ok=True)
        n += 1
    return n


def read_records(out: Path, columns: list[str] | None = None) -> pa.Table:
    """Every record of a run (empty table with the schema when there is none)."""
    paths = shard_paths(out)
    if not paths:
        schema = RECORD_SCHEMA if columns is None else pa.schema([RECORD_SCHEMA.field(c) for c in columns])
        return schema.empty_table()
    dataset = pads.dataset([str(p) for p in paths], schema=RECORD_SCHEMA, format="parquet")
    return dataset.to_table(columns=columns)


def written_keys(out: Path) -> set[tuple[str, str]]:
    """(item_id, task) of every record on disk."""
    table = read_records(out, ["item_id", "task"])
    return set(zip(table.column("item_id").to_pylist(), table.column("task").to_pylist(), strict=True))
