"""Broken run folders: a lost run.json cannot let --resume mix backends, unreadable shards are moved to
quarantine/ and relabelled (score, audit and export name and skip them), and a killed writer's temp shard
never matches `records/*.parquet`."""

from __future__ import annotations

import fnmatch
import json
import os
import subprocess
import sys

import pyarrow as pa
import pyarrow.dataset as ds
import pyarrow.parquet as pq
import pytest

from storage.errors import RunError
from storage.run_folder import RunFolder, bad_shards, read_records
from tests.helpers.umd_data import ROOT, make_umd, run_oval

ARGS = ["--detector", "gt", "--segmenter", "gt", "--grounding", "table:builtin", "--grasp", "none",
        "--batch-size", "1", "--workers", "1", "--no-progress"]
# One manifest row per stage batch: the run writes one shard per item.
SMALL_BATCHES = "[detector]\nbatch_size = 1\n[grounding]\nbatch_size = 1\n[segmenter]\nbatch_size = 1\n"


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    return make_umd(tmp_path_factory.mktemp("umd"), scenes=4, seed=8)


@pytest.fixture(scope="module")
def finished(corpus, tmp_path_factory):
    """A finished run with several shards, and its records."""
    _, manifest = corpus
    folder = tmp_path_factory.mktemp("run")
    (folder / "run.toml").write_text(SMALL_BATCHES)
    ARGS.extend(["--config", str(folder / "run.toml")])
    out = folder / "out"
    res = run_oval(["label", str(manifest), "-o", str(out), *ARGS])
    assert res.returncode == 0, res.stderr[-2000:]
    return out, read_records(out)


def _copy_run(src, dst):
    import shutil

    shutil.copytree(src, dst, ignore=shutil.ignore_patterns(".lock"))
    return dst


def _keys(table: pa.Table) -> list[tuple[str, str]]:
    return sorted(zip(table["item_id"].to_pylist(), table["task"].to_pylist(), strict=True))


def test_resume_without_run_json_is_checked_against_the_shards(corpus, finished, tmp_path):
    _, manifest = corpus
    out = _copy_run(finished[0], tmp_path / "out")
    shards = RunFolder(out).shard_paths()
    shards[-1].unlink()  # a partial run ...
    RunFolder(out).run_json.unlink()  # ... whose run.json is lost
    before = _keys(read_records(out))
    args = [a if a != "none" else "antipodal" for a in ARGS]
    res = run_oval(["label", str(manifest), "-o", str(out), "--resume", *args])
    assert res.returncode == 2, res.stderr[-2000:]
    assert res.stderr.startswith("error: --resume with other backends") and "Traceback" not in res.stderr
    assert "grasp: 'none' -> 'antipodal'" in res.stderr and "shard-" in res.stderr
    assert _keys(read_records(out)) == before, "nothing written"
    res = run_oval(["label", str(manifest), "-o", str(out), "--resume", *ARGS])  # the same backends: fine
    assert res.returncode == 0, res.stderr[-2000:]
    assert _keys(read_records(out)) == _keys(finished[1])


def _break_shards(out) -> list[str]:
    """Truncate one shard, overwrite one with garbage, rewrite one with item_id as int64."""
    shards = RunFolder(out).shard_paths()
    assert len(shards) >= 3
    data = shards[0].read_bytes()
    shards[0].write_bytes(data[: len(data) // 2])
    shards[1].write_bytes(b"PAR1" + os.urandom(300))
    table = pq.read_table(shards[2])
    idx = table.schema.get_field_index("item_id")
    table = table.set_column(idx, "item_id", pa.array(range(len(table)), pa.int64()))
    pq.write_table(table, shards[2])
    return [p.name for p in shards[:3]]


def test_resume_moves_unreadable_shards_to_quarantine_and_relabels_their_items(corpus, finished, tmp_path):
    _, manifest = corpus
    out = _copy_run(finished[0], tmp_path / "out")
    names = _break_shards(out)
    with pytest.raises(RunError, match="record shard"):
        read_records(out)
    assert sorted(b.path.name for b in bad_shards(out)) == sorted(names)
    res = run_oval(["label", str(manifest), "-o", str(out), "--resume", *ARGS])
    assert res.returncode == 0, res.stderr[-2000:]
    assert "Traceback" not in res.stderr
    for name in names:
        lines = [ln for ln in res.stderr.splitlines() if name in ln]
        assert len(lines) == 1 and "quarantine" in lines[0], res.stderr
    assert sorted(p.name for p in (out / "quarantine").iterdir()) == sorted(names), "nothing is deleted"
    resumed = read_records(out)
    assert _keys(resumed) == _keys(finished[1]), "every item has its record again, none twice"
    assert set(resumed["status"].to_pylist()) == {"ok"}


@pytest.mark.parametrize("command", [
    ["score", "umd", "{out}", "-o", "{tmp}/score.md"],
    ["audit", "{out}", "-o", "{tmp}/audit"],
    ["export", "coco", "{out}", "-o", "{tmp}/coco.json"],
    ["export", "graspnet", "{out}", "-o", "{tmp}/graspnet"],
])
def test_score_audit_and_export_name_and_skip_a_bad_shard(finished, tmp_path, command):
    out = _copy_run(finished[0], tmp_path / "out")
    bad = RunFolder(out).shard_paths()[0]
    n_bad = pq.read_metadata(bad).num_rows
    bad.write_bytes(b"garbage, not parquet")
    args = [a.format(out=out, tmp=tmp_path) for a in command]
    res = run_oval(args)
    assert res.returncode in (0, 1), res.stderr[-2000:]
    assert "Traceback" not in res.stderr
    assert f"warning: skipped record shard {bad}" in res.stderr
    assert len(read_records(out, skip_bad=True, on_skip=lambda b: None)) == len(finished[1]) - n_bad


def test_wrong_column_types_are_an_error_naming_the_shard(finished, tmp_path):
    out = _copy_run(finished[0], tmp_path / "out")
    _break_shards(out)
    skipped = []
    table = read_records(out, ["item_id", "task"], skip_bad=True, on_skip=skipped.append)
    reasons = " | ".join(b.reason for b in skipped)
    assert len(skipped) == 3 and "column 'item_id' is int64, records have string" in reasons
    assert table.schema.field("item_id").type == pa.string()


def test_a_killed_writers_temp_shard_never_matches_the_records_glob(finished, tmp_path):
    out = _copy_run(finished[0], tmp_path / "out")
    code = (
        "import os, sys\n"
        "from storage.atomic import atomic_write\n"
        "from storage.run_folder import RunFolder\n"
        "def write(fh):\n"
        "    fh.write(b'PAR1 half a shard'); fh.flush(); os.kill(os.getpid(), 9)\n"
        f"atomic_write(RunFolder({str(out)!r}).new_shard_path(), write)\n"
    )
    res = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, timeout=60)
    assert res.returncode == -9
    records = out / "records"
    leftovers = [p.name for p in records.iterdir() if p.name.startswith(".")]
    assert len(leftovers) == 1, "the killed writer left its temp file"
    # duckdb and polars expand `records/*.parquet` matching dot-files too: fnmatch has those semantics
    matched = [p for p in records.iterdir() if fnmatch.fnmatch(p.name, "*.parquet")]
    assert leftovers[0] not in {p.name for p in matched}
    assert ds.dataset([str(p) for p in matched], format="parquet").to_table().num_rows == len(finished[1])
    assert ds.dataset(str(records), format="parquet").to_table().num_rows == len(finished[1])
    assert len(read_records(out)) == len(finished[1])
    assert json.loads((out / "run.json").read_text())["records"]
