"""Inputs and OUT in object storage: a UMD-layout sample on a real S3-compatible HTTP server (moto's
standalone server, on 127.0.0.1), labelled from `s3://bucket/...` into a local OUT and into
`s3://bucket/runs/...`, resumed, scored and exported; the run lock as a lock object; the credentials come
from the AWS variables and are written nowhere (neither in a local file nor in an object)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.fs as pafs
import pytest

from manifests.io import read_manifest, write_manifest
from schemas.rle import decode_mask
from storage.datafiles import clear_cache, load_label
from storage.errors import InputError
from storage.fs import read_bytes, resolve
from storage.object_lock import MAX_LOCK_BYTES
from storage.objects import ObjectPath
from storage.run_folder import RunFolder, drop_records, load_run_json, read_records
from tests.helpers.s3_server import admin_fs, all_objects, moto_s3_env
from tests.helpers.umd_data import OVAL, ROOT, gt_mask, make_umd, run_oval

pytest.importorskip("moto.server")
pytest.importorskip("boto3")  # the S3 run lock's conditional put (the `s3` extra)

ARGS = ["--detector", "gt", "--segmenter", "gt", "--grounding", "table:builtin", "--grasp", "none",
        "--workers", "1", "--batch-size", "2", "--no-progress"]
BUCKET = "oval-data"


@pytest.fixture(scope="module")
def s3_env():
    """The server, and the AWS variables that point at it (a random secret, to grep for)."""
    with moto_s3_env() as env:
        yield env


def _upload(s3_env, folder: Path, prefix: str, scenes: int, seed: int) -> tuple[Path, str, list[dict]]:
    """A UMD sample under s3://BUCKET/<prefix>/: the files, and a manifest whose paths are relative to it."""
    root, manifest = make_umd(folder, scenes=scenes, seed=seed)
    rows = read_manifest(manifest).to_pylist()
    for row in rows:
        for col in ("rgb_path", "depth_path", "label_path"):
            row[col] = "umd/" + str(Path(row[col]).relative_to(root))
    local = write_manifest(pa.Table.from_pylist(rows, schema=read_manifest(manifest).schema), folder / "rel.parquet")
    s3 = admin_fs(s3_env)
    s3.create_dir(BUCKET)
    pafs.copy_files(str(root), f"{BUCKET}/{prefix}/umd", destination_filesystem=s3)
    pafs.copy_files(str(local), f"{BUCKET}/{prefix}/m.parquet", destination_filesystem=s3)
    return root, f"s3://{BUCKET}/{prefix}/m.parquet", rows


@pytest.fixture(scope="module")
def uploaded(s3_env, tmp_path_factory):
    """A UMD sample of 3 scenes under s3://BUCKET/data/."""
    return _upload(s3_env, tmp_path_factory.mktemp("s3umd"), "data", scenes=3, seed=3)


def test_the_manifest_and_its_files_read_from_s3(uploaded):
    root, uri, rows = uploaded
    table = read_manifest(uri)
    assert table.column("rgb_path")[0].as_py().startswith(f"s3://{BUCKET}/data/umd/")
    clear_cache()
    label_uri = table.column("label_path")[0].as_py()
    local = root / label_uri.removeprefix(f"s3://{BUCKET}/data/umd/")
    np.testing.assert_array_equal(load_label(label_uri), load_label(str(local)))


def test_a_missing_object_or_one_over_the_bound_is_an_input_error(uploaded):
    with pytest.raises(InputError, match="not found"):
        load_label(f"s3://{BUCKET}/data/umd/none.mat")
    with pytest.raises(InputError, match="over the limit"):
        read_bytes(uploaded[1], limit=16)


def test_relative_paths_resolve_inside_the_bucket():
    assert resolve("s3://b/data", "umd/x/../y.png") == "s3://b/data/umd/y.png"
    assert resolve("s3://b/data", "/abs/y.png") == "/abs/y.png"
    assert resolve("s3://b/data", "gs://other/y.png") == "gs://other/y.png"


def test_label_resume_score_export_from_s3(uploaded, s3_env, tmp_path):
    root, uri, rows = uploaded
    out = tmp_path / "out"
    first = run_oval(["label", uri, "-o", str(out), *ARGS])
    assert first.returncode == 0, first.stderr[-3000:]
    records = read_records(out)
    assert len(records) == sum(len(r["tasks"]) for r in rows)
    for rec in records.to_pylist():
        assert rec["status"] == "ok" and rec["rgb_path"].startswith(f"s3://{BUCKET}/data/umd/")
        local = str(root / rec["label_path"].removeprefix(f"s3://{BUCKET}/data/umd/"))
        np.testing.assert_array_equal(decode_mask(rec["mask"]), gt_mask(local, rec["task"]))

    shards = RunFolder(out).shard_paths()
    shards[0].unlink()  # a lost shard: --resume labels its records again, and nothing else
    again = run_oval(["label", uri, "-o", str(out), "--resume", *ARGS])
    assert again.returncode == 0, again.stderr[-3000:]
    resumed = read_records(out)
    keys = sorted(zip(resumed["item_id"].to_pylist(), resumed["task"].to_pylist(), strict=True))
    assert keys == sorted(zip(records["item_id"].to_pylist(), records["task"].to_pylist(), strict=True))

    score = run_oval(["score", "umd", str(out), "-f", "json", "-j", "1"])
    assert score.returncode == 0, score.stderr[-3000:]
    assert json.loads(score.stdout)["scores"]["average"] == pytest.approx(1.0, abs=1e-12)
    coco = run_oval(["export", "coco", str(out), "-o", str(tmp_path / "c.json"), "--no-progress"])
    assert coco.returncode == 0, coco.stderr[-3000:]
    assert len(json.loads((tmp_path / "c.json").read_text())["annotations"]) == len(records)

    secret = s3_env["AWS_SECRET_ACCESS_KEY"].encode()
    for path in out.rglob("*"):
        if path.is_file():
            assert secret not in path.read_bytes(), f"the secret was written to {path}"


def _bucket_bytes(s3_env) -> dict[str, bytes]:
    """Every object in the bucket, read by the test's own filesystem."""
    fs = admin_fs(s3_env)
    out = {}
    for info in all_objects(fs, BUCKET):
        with fs.open_input_stream(info.path) as fh:
            out[info.path] = fh.read()
    return out


def test_label_resume_score_export_with_out_in_s3(uploaded, s3_env, tmp_path):
    """`oval label s3://.../m.parquet -o s3://.../out`, then --resume, score and export read it back."""
    root, uri, rows = uploaded
    out = f"s3://{BUCKET}/runs/one"
    first = run_oval(["label", uri, "-o", out, *ARGS])
    assert first.returncode == 0, first.stderr[-3000:]
    records = read_records(out)
    assert len(records) == sum(len(r["tasks"]) for r in rows)
    for rec in records.to_pylist():
        assert rec["status"] == "ok"
        local = str(root / rec["label_path"].removeprefix(f"s3://{BUCKET}/data/umd/"))
        np.testing.assert_array_equal(decode_mask(rec["mask"]), gt_mask(local, rec["task"]))
    summary = load_run_json(out)
    assert summary["out"] == out and summary["records"]["records"] == len(records)
    names = sorted(k.removeprefix(f"{BUCKET}/runs/one/") for k in _bucket_bytes(s3_env) if "/runs/one/" in k)
    assert names[-1] == "run.json" and all(n.startswith("records/shard-") for n in names[:-1]), names
    # no lock, part or staged object is left once the run is over
    assert not any(n.startswith((".lock", ".todo", ".staging")) for n in names)

    refused = run_oval(["label", uri, "-o", out, *ARGS])  # never overwritten without --resume
    assert refused.returncode == 2 and "not empty" in refused.stderr

    lost = (records["item_id"][0].as_py(), records["task"][0].as_py())
    assert drop_records(out, {lost}) == 1  # a lost record: --resume labels it again, and nothing else
    again = run_oval(["label", uri, "-o", out, "--resume", *ARGS])
    assert again.returncode == 0, again.stderr[-3000:]
    resumed = read_records(out)
    keys = sorted(zip(resumed["item_id"].to_pylist(), resumed["task"].to_pylist(), strict=True))
    assert keys == sorted(zip(records["item_id"].to_pylist(), records["task"].to_pylist(), strict=True))
    assert load_run_json(out)["this_run"]["records_written"] == 1 and not RunFolder(out).lock.exists()

    score = run_oval(["score", "umd", out, "-f", "json", "-j", "1"])
    assert score.returncode == 0, score.stderr[-3000:]
    assert json.loads(score.stdout)["scores"]["average"] == pytest.approx(1.0, abs=1e-12)
    coco = run_oval(["export", "coco", out, "-o", str(tmp_path / "c.json"), "--no-progress"])
    assert coco.returncode == 0, coco.stderr[-3000:]
    assert len(json.loads((tmp_path / "c.json").read_text())["annotations"]) == len(records)
    audit = run_oval(["audit", out, "-o", str(tmp_path / "report"), "--all", "--no-progress"])
    assert audit.returncode == 0, audit.stderr[-3000:]
    html = (tmp_path / "report" / "index.html").read_text(encoding="utf-8")
    assert html.count('<article class="rec"') == len(records) and "rgb file not found" not in html
    masks = run_oval(["export", "masks", out, "-o", str(tmp_path / "masks"), "--no-progress"])
    assert masks.returncode == 0, masks.stderr[-3000:]
    assert len(list((tmp_path / "masks").rglob("*.png"))) == len(records)

    secret = s3_env["AWS_SECRET_ACCESS_KEY"].encode()
    for key, data in _bucket_bytes(s3_env).items():
        assert secret not in data, f"the secret was written to s3://{key}"
    for path in tmp_path.rglob("*"):
        if path.is_file():
            assert secret not in path.read_bytes(), f"the secret was written to {path}"


@pytest.fixture(scope="module")
def uploaded_bigger(s3_env, tmp_path_factory):
    """A UMD sample of 8 scenes under s3://BUCKET/big/, for a kill to land part way."""
    _, uri, rows = _upload(s3_env, tmp_path_factory.mktemp("s3big"), "big", scenes=8, seed=5)
    return uri, rows


def test_sigkill_leaves_a_lock_to_remove_by_hand_then_resume_gives_every_record_once(uploaded_bigger, s3_env,
                                                                                       tmp_path):
    uri, rows = uploaded_bigger
    out = f"s3://{BUCKET}/runs/killed"
    config = tmp_path / "run.toml"
    config.write_text("[detector]\nbatch_size = 1\n[grounding]\nbatch_size = 1\n[segmenter]\nbatch_size = 1\n")
    args = [*ARGS, "--batch-size", "1", "--config", str(config)]
    proc = subprocess.Popen([*OVAL, "label", uri, "-o", out, *args], cwd=ROOT, env=dict(os.environ),
                            start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 240
    try:
        while time.monotonic() < deadline and proc.poll() is None and not RunFolder(out).shard_paths():
            time.sleep(0.1)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(30)
    expected = {(r["item_id"], t) for r in rows for t in r["tasks"]}
    partial = read_records(out)
    assert 0 < len(partial) < len(expected), "the kill must land part way"

    lock = RunFolder(out).lock
    refused = run_oval(["label", uri, "-o", out, "--resume", *args])
    assert refused.returncode == 2 and f"aws s3 rm {lock}" in refused.stderr, refused.stderr[-2000:]
    lock.unlink()  # the way out the error names, once the run is known to be dead
    done = run_oval(["label", uri, "-o", out, "--resume", *args])
    assert done.returncode == 0, done.stderr[-3000:]
    resumed = read_records(out)
    keys = Counter(zip(resumed["item_id"].to_pylist(), resumed["task"].to_pylist(), strict=True))
    assert set(keys) == expected and max(keys.values()) == 1, "every record, none twice"
    assert set(resumed["status"].to_pylist()) == {"ok"}
    left = [k for k in _bucket_bytes(s3_env) if k.startswith(f"{BUCKET}/runs/killed/.")]
    assert not left, f"the lock, parts and staged shards are gone: {left}"


def test_a_held_lock_object_refuses_a_second_run_with_one_line(uploaded, s3_env):
    out = f"s3://{BUCKET}/runs/locked"
    lock = ObjectPath(f"{out}/.lock")
    lock.write_bytes(json.dumps({"run": "abc123", "host": "elsewhere", "pid": 7, "started": "then"}).encode())
    res = run_oval(["label", uploaded[1], "-o", out, *ARGS])
    assert res.returncode == 2, res.stderr[-3000:]
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: another `oval label` is writing to"), res.stderr
    assert f"{out}/.lock" in lines[0] and "'abc123'" in lines[0] and f"aws s3 rm {out}/.lock" in lines[0]
    assert not RunFolder(out).records.exists()  # nothing was written
    assert json.loads(lock.read_bytes(4096))["run"] == "abc123"  # and the other run's lock is left alone


def test_a_lock_object_over_the_bound_is_not_read(uploaded, s3_env):
    out = f"s3://{BUCKET}/runs/biglock"
    ObjectPath(f"{out}/.lock").write_bytes(b"x" * (MAX_LOCK_BYTES + 1))
    res = run_oval(["label", uploaded[1], "-o", out, *ARGS])
    assert res.returncode == 2
    assert f"{out}/.lock is {MAX_LOCK_BYTES + 1} bytes, over the limit" in res.stderr


def test_an_out_uri_other_than_s3_is_refused_with_one_line(uploaded, tmp_path):
    res = run_oval(["label", uploaded[1], "-o", f"gs://{BUCKET}/out", *ARGS])
    assert res.returncode == 2
    assert res.stderr.strip().startswith("error:") and "s3://" in res.stderr and len(res.stderr.splitlines()) == 1
