"""Workers write shards into the run's staging folder; only the driver holding the lock commits them into
records/. A Ray worker lives in a process group of its own, so a killed driver's worker can still write
its shard after the next `--resume` has planned: that late shard must never become a record."""

from __future__ import annotations

import pyarrow as pa
import pytest

from pipeline.run import check_out_dir
from schemas.record import RECORD_SCHEMA, new_record
from storage.errors import RunError
from storage.run_folder import (
    RunFolder,
    close_staging,
    commit_shard,
    open_staging,
    read_records,
    write_staged_shard,
)


def _records(ids: list[str]) -> pa.Table:
    rows = []
    for item_id in ids:
        r = new_record({"item_id": item_id, "rgb_path": "x.png", "objects": []}, "cut")
        r["status"] = "ok"
        rows.append(r)
    return pa.Table.from_pylist(rows, schema=RECORD_SCHEMA)


def test_a_staged_shard_is_no_record_until_committed(tmp_path):
    staging = open_staging(tmp_path)
    path = write_staged_shard(staging, _records(["a", "b"]))
    assert path.parent == staging and read_records(tmp_path, must_exist=False).num_rows == 0
    committed = commit_shard(tmp_path, staging, path.name)
    assert committed.parent == RunFolder(tmp_path).records and not path.exists()
    assert read_records(tmp_path).column("item_id").to_pylist() == ["a", "b"]
    close_staging(staging)
    assert not RunFolder(tmp_path).staging.exists()


def test_a_late_worker_of_a_killed_run_never_adds_a_record(tmp_path):
    killed = open_staging(tmp_path)  # the killed run's folder; its driver is gone
    early = write_staged_shard(killed, _records(["a"]))  # written before the kill, never committed
    resumed = open_staging(tmp_path)  # the next run, under the lock
    assert not killed.exists() and not early.exists() and resumed.is_dir()
    with pytest.raises(FileNotFoundError):  # the late worker finishes its batch after the resume began
        write_staged_shard(killed, _records(["b"]))
    assert not killed.exists()  # the write did not bring the dead run's folder back
    assert read_records(tmp_path, must_exist=False).num_rows == 0
    assert list(RunFolder(tmp_path).staging.iterdir()) == [resumed]


def test_commit_takes_only_shard_names(tmp_path):
    staging = open_staging(tmp_path)
    for name in ("../run.json", "shard-x.parquet/../../y", "other.parquet", "shard-x.txt"):
        with pytest.raises(RunError, match="is not a shard name"):
            commit_shard(tmp_path, staging, name)


def test_a_killed_runs_staging_folder_does_not_block_a_fresh_start(tmp_path):
    out = tmp_path / "out"
    open_staging(out)
    (out / ".lock").touch()
    check_out_dir(out, resume=False)  # only a killed run's lock and staging: may start afresh
    (out / "run.json").write_text("{}")
    with pytest.raises(RunError, match="not empty"):
        check_out_dir(out, resume=False)


def test_a_staging_link_in_a_hostile_run_folder_is_never_followed(tmp_path):
    outside = tmp_path / "home"
    outside.mkdir()
    (outside / "keep.txt").write_text("mine")
    out = tmp_path / "out"
    out.mkdir()
    (out / ".staging").symlink_to(outside, target_is_directory=True)
    staging = open_staging(out)
    assert (outside / "keep.txt").read_text() == "mine" and staging.parent == out / ".staging"
    assert not (out / ".staging").is_symlink()
    inner = tmp_path / "out2"
    open_staging(inner)
    (inner / ".staging" / "link").symlink_to(outside, target_is_directory=True)
    open_staging(inner)
    assert (outside / "keep.txt").exists()


def test_a_run_ends_by_removing_every_staging_folder(tmp_path):
    """Under the lock every other staging folder is a dead run's: the run's end removes them all."""
    ours = open_staging(tmp_path)
    dead = RunFolder(tmp_path).staging / "a-dead-runs-id"
    dead.mkdir()
    (dead / "shard-late.parquet").write_bytes(b"late")
    close_staging(ours)
    assert not RunFolder(tmp_path).staging.exists()


@pytest.mark.parametrize("end", ["open", "close"])
def test_staging_is_cleared_while_a_late_worker_keeps_writing(tmp_path, end):
    """The race the kill test met: a dead run's worker writing shard after shard into its folder while the
    next run deletes it. Deleting never fails on a file that appeared meanwhile, and no write lands after."""
    import threading

    dead = open_staging(tmp_path)
    stop, wrote, refused = threading.Event(), [], []

    def late_worker():
        i = 0
        while not stop.is_set():
            try:
                wrote.append(write_staged_shard(dead, _records([f"late-{i}"])))
            except OSError:
                refused.append(i)
            i += 1

    worker = threading.Thread(target=late_worker)
    worker.start()
    try:
        while len(wrote) < 3:
            pass  # the worker is writing
        for _ in range(20):
            if end == "open":
                open_staging(tmp_path)  # the next run's start: every other folder goes
            else:
                close_staging(open_staging(tmp_path))  # and a run's end
    finally:
        stop.set()
        worker.join()
    assert refused  # the worker's writes failed once its folder was gone
    assert not dead.exists() and not any(p.exists() for p in wrote)
    assert read_records(tmp_path, must_exist=False).num_rows == 0
