"""Inputs in object storage: a UMD-layout sample on a real S3-compatible HTTP server (moto's standalone
server, on 127.0.0.1), labelled from `s3://bucket/...`, resumed, scored and exported; the credentials come
from the AWS variables and are written nowhere."""

from __future__ import annotations

import json
import secrets
import socket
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
from storage.run_folder import RunFolder, read_records
from tests.helpers.umd_data import gt_mask, make_umd, run_oval

moto_server = pytest.importorskip("moto.server")

ARGS = ["--detector", "gt", "--segmenter", "gt", "--grounding", "table:builtin", "--grasp", "none",
        "--workers", "1", "--batch-size", "2", "--no-progress"]
BUCKET = "oval-data"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def s3_env():
    """The server, and the AWS variables that point at it (a random secret, to grep for)."""
    port = _free_port()
    server = moto_server.ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    server.start()
    env = {"AWS_ACCESS_KEY_ID": "oval-test-key", "AWS_SECRET_ACCESS_KEY": "s3cr3t-" + secrets.token_hex(16),
           "AWS_ENDPOINT_URL_S3": f"http://127.0.0.1:{port}", "AWS_REGION": "us-east-1"}
    with pytest.MonkeyPatch.context() as mp:
        for k, v in env.items():
            mp.setenv(k, v)
        yield env
    server.stop()


@pytest.fixture(scope="module")
def uploaded(s3_env, tmp_path_factory):
    """A UMD sample under s3://BUCKET/data/: the files, and a manifest whose paths are relative to it."""
    folder = tmp_path_factory.mktemp("s3umd")
    root, manifest = make_umd(folder, scenes=3, seed=3)
    rows = read_manifest(manifest).to_pylist()
    for row in rows:
        for col in ("rgb_path", "depth_path", "label_path"):
            row[col] = "umd/" + str(Path(row[col]).relative_to(root))
    local = write_manifest(pa.Table.from_pylist(rows, schema=read_manifest(manifest).schema), folder / "rel.parquet")
    s3 = pafs.S3FileSystem(endpoint_override=s3_env["AWS_ENDPOINT_URL_S3"].removeprefix("http://"), scheme="http",
                           region="us-east-1", allow_bucket_creation=True)
    s3.create_dir(BUCKET)
    pafs.copy_files(str(root), f"{BUCKET}/data/umd", destination_filesystem=s3)
    pafs.copy_files(str(local), f"{BUCKET}/data/m.parquet", destination_filesystem=s3)
    return root, f"s3://{BUCKET}/data/m.parquet", rows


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


def test_out_in_object_storage_is_refused_with_one_line(uploaded, tmp_path):
    res = run_oval(["label", uploaded[1], "-o", f"s3://{BUCKET}/out", *ARGS])
    assert res.returncode == 2
    assert res.stderr.strip().startswith("error:") and "object storage" in res.stderr
