"""What the driver holds, without Ray: key digests, the manifest scanned in batches, the run's part files,
keyed shards, and the summary counted one shard at a time."""

from __future__ import annotations

import json

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from manifests.errors import ManifestError
from manifests.io import read_manifest, scan_manifest, write_manifest
from pipeline.summary import record_stats
from pipeline.todo import count_manifest, left_to_do, part_rows, write_todo
from schemas.manifest import MANIFEST_SCHEMA
from schemas.record import new_record, records_table
from storage.keys import KeySet, key_digests
from storage.run_folder import RunFolder, write_shard, written_key_set, written_keys


def _manifest(tmp_path, n: int, tasks=("grasp", "cut")):
    rows = [{"item_id": f"item-{i:05d}", "rgb_path": f"rgb/{i}.png", "tasks": list(tasks), "objects": ["knife"]}
            for i in range(n)]
    return write_manifest(pa.Table.from_pylist(rows, schema=MANIFEST_SCHEMA), tmp_path / "m.parquet")


def test_key_digests_tell_pairs_apart_that_spell_the_same_text():
    a = key_digests(["a\x1fb", "a"], ["c", "b\x1fc"])
    assert a[0] != a[1]
    keys = KeySet([key_digests(["x", "y"], ["grasp", "cut"])])
    assert keys.contains(key_digests(["x", "y", "x"], ["grasp", "grasp", "cut"])).tolist() == [True, False, False]
    assert len(keys) == 2 and keys.nbytes == 32
    assert KeySet().contains(key_digests(["x"], ["grasp"])).tolist() == [False]


def test_the_scan_gives_the_whole_manifest_in_bounded_batches(tmp_path):
    path = _manifest(tmp_path, 10)
    batches = list(scan_manifest(path, batch_rows=3))
    assert [len(b) for b in batches] == [3, 3, 3, 1]
    assert pa.concat_tables(batches).equals(read_manifest(path))
    assert count_manifest(path) == 10 and count_manifest(path, limit=4) == 4


def test_a_duplicate_across_batches_names_its_rows(tmp_path):
    rows = [{"item_id": f"i{k}", "rgb_path": "x.png", "tasks": ["grasp"]} for k in range(5)]
    rows[4]["item_id"] = "i1"
    path = tmp_path / "dup.parquet"
    pq.write_table(pa.Table.from_pylist(rows, schema=MANIFEST_SCHEMA), path)
    with pytest.raises(ManifestError, match=r"'i1' at rows \[2, 5\]"):
        list(scan_manifest(path, batch_rows=2))


def test_a_bad_row_in_a_later_batch_is_named_by_its_file_row(tmp_path):
    rows = [{"item_id": f"i{k}", "rgb_path": "x.png", "tasks": ["grasp"]} for k in range(5)]
    rows[3]["tasks"] = []
    path = tmp_path / "bad.parquet"
    pq.write_table(pa.Table.from_pylist(rows, schema=MANIFEST_SCHEMA), path)
    with pytest.raises(ManifestError, match=r"row 4 \(i3\): no tasks"):
        list(scan_manifest(path, batch_rows=2))


def test_left_to_do_keeps_only_the_tasks_without_a_record(tmp_path):
    table = read_manifest(_manifest(tmp_path, 3))
    done = KeySet([key_digests(["item-00000", "item-00001", "item-00001"], ["grasp", "grasp", "cut"])])
    left = left_to_do(table, done)
    assert left.column("item_id").to_pylist() == ["item-00000", "item-00002"]
    assert left.column("tasks").to_pylist() == [["cut"], ["grasp", "cut"]]


def test_the_parts_hold_the_rows_left_in_order(tmp_path):
    path = _manifest(tmp_path, 100)
    out = tmp_path / "out"
    todo = write_todo(out, path, 90, KeySet(), batch_size=4, workers=2)
    parts = [pq.read_table(p) for p in todo.parts]
    assert all(len(p) % 4 == 0 for p in parts[:-1]) and len(parts) >= 8
    ids = pa.concat_tables(parts).column("item_id").to_pylist()
    assert ids == [f"item-{i:05d}" for i in range(90)]
    assert (todo.items, todo.tasks) == (90, 180)
    assert part_rows(1_000_000, 16, 2) == 4096 and part_rows(10, 16, 2) == 16


def _records(ids, task="grasp", status="ok"):
    rows = []
    for i in ids:
        rec = new_record({"item_id": i, "rgb_path": "x.png", "objects": ["knife"]}, task)
        rec["status"], rec["object_label"] = status, "knife"
        rows.append(rec)
    return records_table(rows)


def test_a_keyed_shard_written_twice_is_one_shard(tmp_path):
    table = _records(["a", "b"])
    first = write_shard(tmp_path, table, keyed=True)
    again = write_shard(tmp_path, table, keyed=True)
    assert first == again and len(RunFolder(tmp_path).shard_paths()) == 1
    assert write_shard(tmp_path, _records(["c"]), keyed=True) != first


def test_resume_keys_and_the_summary_are_read_a_shard_at_a_time(tmp_path):
    write_shard(tmp_path, _records(["a", "b"]))
    write_shard(tmp_path, _records(["b"], task="cut", status="no_mask"))
    keys = written_key_set(tmp_path)
    assert len(keys) == len(written_keys(tmp_path)) == 3
    assert keys.contains(key_digests(["b", "a"], ["cut", "cut"])).tolist() == [True, False]
    stats = record_stats(tmp_path)
    assert stats["records"] == 3 and stats["items"] == 2
    assert stats["by_status"] == {"no_mask": 1, "ok": 2}
    assert stats["by_task"] == {"cut": 1, "grasp": 2} and stats["by_object"] == {"knife": 3}


@pytest.mark.parametrize("fmt", ["csv", "jsonl"])
def test_text_manifests_are_scanned_as_read(tmp_path, fmt):
    """CSV and JSONL are parsed a batch at a time (a generator, not the whole file first): batches of the
    asked size, rows named by their file line or row in a later batch, duplicates across batches found."""
    rows = [{"item_id": f"i{k}", "rgb_path": "x.png", "tasks": ["grasp"]} for k in range(7)]

    def write(rows, name):
        path = tmp_path / f"{name}.{fmt}"
        if fmt == "csv":
            path.write_text("item_id,rgb_path,tasks\n" + "".join(
                f"{r['item_id']},{r['rgb_path']},{';'.join(r['tasks']) or ''}\n" for r in rows))
        else:
            path.write_text("".join(json.dumps(r) + "\n" for r in rows))
        return path

    path = write(rows, "ok")
    assert [len(b) for b in scan_manifest(path, batch_rows=3)] == [3, 3, 1]
    assert pa.concat_tables(list(scan_manifest(path, batch_rows=3))).equals(read_manifest(path))
    late = [dict(r) for r in rows]
    late[6]["rgb_path"] = " "
    scan = scan_manifest(write(late, "late"), batch_rows=3)
    assert len(next(scan)) == 3  # parsed as read: the first batch comes before the bad last row is seen
    line = 8 if fmt == "csv" else 7  # the CSV's header is line 1
    with pytest.raises(ManifestError, match=rf"late\.{fmt}:{line}: empty rgb_path"):
        list(scan)
    bad = [dict(r) for r in rows]
    bad[5]["item_id"] = "i1"
    with pytest.raises(ManifestError, match=r"'i1' at rows \[2, 6\]"):
        list(scan_manifest(write(bad, "dup"), batch_rows=2))


def test_an_overlong_jsonl_line_is_refused_before_it_is_parsed(tmp_path, monkeypatch):
    import manifests.io as mio

    monkeypatch.setattr(mio, "MAX_LINE_CHARS", 100)
    path = tmp_path / "long.jsonl"
    path.write_text('{"item_id": "a", "rgb_path": "x.png", "tasks": ["grasp"]}\n'
                    + json.dumps({"item_id": "b", "rgb_path": "y" * 200, "tasks": ["grasp"]}) + "\n")
    with pytest.raises(ManifestError, match=r"long\.jsonl:2: a line of over 100 characters"):
        list(scan_manifest(path))
