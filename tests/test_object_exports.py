"""`oval audit` and every `oval export` read a run folder in object storage (`s3://bucket/runs/...`) on a
real S3-compatible server (moto's, on 127.0.0.1), the images its records name too, and give the same
output as from a local copy of the run folder. Their output stays local."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import cv2
import numpy as np
import pyarrow.fs as pafs
import pyarrow.parquet as pq
import pytest
from test_audit_records import write_run
from typer.testing import CliRunner

from schemas.record import new_record, records_table
from schemas.rle import encode_mask
from tests.helpers.s3_server import admin_fs, moto_s3_env
from tools.cli import app

pytest.importorskip("moto.server")

BUCKET = "oval-exports"
H, W = 120, 160
FX = 140.0
ITEMS = ["tools/mug_01/mug_01_00000001", "tools/knife_02/knife_02_00000003", "tools/cup_03/cup_03_00000002"]


@pytest.fixture(scope="module")
def s3_env():
    with moto_s3_env(BUCKET) as env:
        yield env


def _grasp(u: float, v: float, angle: float, z: float, k: int) -> dict:
    rot = [float(x) for x in np.eye(3).ravel()]
    return {
        "score": 0.9 - 0.1 * k, "width": 0.03, "height": 0.02, "depth": 0.015, "rotation": rot,
        "translation": [0.01 * k, 0.0, z], "contact_points": [0.0, 0.0, z, 0.01, 0.0, z], "center_px": [u, v],
        "angle": angle, "width_px": 20.0 + k, "min_friction": 0.2 + 0.1 * k,
        "pick": {"x": 0.0, "y": 0.0, "z": 0.0, "yaw": angle},
    }


def _upload(s3_env, local: Path, uri: str) -> str:
    pafs.copy_files(str(local), uri.removeprefix("s3://"), destination_filesystem=admin_fs(s3_env))
    return uri


@pytest.fixture(scope="module")
def run(s3_env, tmp_path_factory) -> tuple[Path, str, list[dict]]:
    """A run of 3 items x 2 tasks in two shards whose images are in the bucket: the run folder both local
    and under s3://BUCKET/runs/one."""
    root = tmp_path_factory.mktemp("s3run")
    data = root / "data"
    rows = []
    for i, item in enumerate(ITEMS):
        rgb, depth = data / f"{item}_rgb.jpg", data / f"{item}_depth.png"
        rgb.parent.mkdir(parents=True, exist_ok=True)
        img = np.full((H, W, 3), 60 + 40 * i, np.uint8)
        cv2.rectangle(img, (30, 20), (110, 90), (200, 30, 30), -1)
        cv2.imwrite(str(rgb), img)
        cv2.imwrite(str(depth), np.full((H, W), 600 + i, np.uint16))
        uri = f"s3://{BUCKET}/data/{item}"
        base = {"item_id": item, "source": "umd", "rgb_path": f"{uri}_rgb.jpg", "depth_path": f"{uri}_depth.png",
                "intrinsics": [FX, FX, W / 2 - 0.5, H / 2 - 0.5], "split": "test" if i == 0 else "train",
                "objects": ["mug"], "image_width": W, "image_height": H}
        for t, task in enumerate(("grasp", "contain")):
            mask = np.zeros((H, W), bool)
            mask[25 + 5 * t:80, 35 + 10 * i:100] = True
            rec = new_record(base, task)
            rec.update(status="ok", mask=encode_mask(mask), object_label="mug", object_box=[30.0, 20.0, 110.0, 90.0],
                       part="handle", grasps=[_grasp(60.0 + 10 * k, 50.0 + 5 * t, 0.3 * k - 0.4, 0.6, k)
                                              for k in range(1 + t)],
                       grasp_frame="camera")
            rows.append(rec)
    rows[-1].update(status="no_part", mask=None, grasps=[])
    out = root / "out"
    (out / "records").mkdir(parents=True)
    pq.write_table(records_table(rows[:3]), out / "records" / "shard-0.parquet")
    pq.write_table(records_table(rows[3:]), out / "records" / "shard-1.parquet")
    (out / "run.json").write_text(json.dumps({"config": {"grasp": {"finger_width": 0.012}}}))
    _upload(s3_env, data, f"s3://{BUCKET}/data")
    return out, _upload(s3_env, out, f"s3://{BUCKET}/runs/one"), rows


def _tree(folder: Path) -> dict[str, bytes]:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _export(args: list[str], dest: Path) -> dict[str, bytes]:
    """Run `oval` with `args` + `-o dest`; what it wrote, and the folder removed (so the next export of
    the same kind writes the same path)."""
    res = CliRunner().invoke(app, [*args, "-o", str(dest)])
    assert res.exit_code == 0, res.output
    written = {"": dest.read_bytes()} if dest.is_file() else _tree(dest)
    if dest.is_file():
        dest.unlink()
    else:
        shutil.rmtree(dest)
    return written


EXPORTS = {  # format -> (extra args, a file every export of it writes)
    "graspnet": ([], "index.jsonl"),
    "contact-graspnet": ([], "index.jsonl"),
    "masks": ([], "index.jsonl"),
    "cornell": ([], "index.jsonl"),
    "jacquard": ([], "index.jsonl"),
    "yolo-seg": ([], "dataset.yaml"),
    "label-studio": ([], "tasks.json"),
    "coco": ([], ""),
}


def _undated(coco: bytes) -> dict:
    data = json.loads(coco)
    assert data["info"].pop("date_created")
    return data


@pytest.mark.parametrize("fmt", list(EXPORTS))
def test_each_export_from_s3_equals_the_export_of_a_local_copy(run, tmp_path, fmt):
    local, uri, rows = run
    extra, own = EXPORTS[fmt]
    dest = tmp_path / ("x.json" if fmt == "coco" else "x")
    from_local = _export(["export", fmt, str(local), *extra, "--no-progress"], dest)
    from_s3 = _export(["export", fmt, uri, *extra, "--no-progress"], dest)
    assert own in from_s3 and len(from_s3) > (0 if fmt == "coco" else 1), sorted(from_s3)
    assert sorted(from_s3) == sorted(from_local)
    if fmt == "coco":  # the one difference: the time of writing
        from_local, from_s3 = ({"": _undated(d[""])} for d in (from_local, from_s3))
    for name, data in from_local.items():
        assert from_s3[name] == data, f"{fmt}: {name} differs"


def test_yolo_copies_images_in_object_storage(run, tmp_path):
    local, uri, rows = run
    files = _export(["export", "yolo-seg", uri, "--no-progress"], tmp_path / "y")
    images = {k: v for k, v in files.items() if k.startswith("images/")}
    assert len(images) == len(ITEMS)  # copies (no link can point into a bucket), byte for byte
    originals = {(local.parent / "data" / f"{i}_rgb.jpg").read_bytes() for i in ITEMS}
    assert set(images.values()) == originals


def test_label_studio_keeps_the_uris_of_images_in_object_storage(run, tmp_path):
    _, uri, rows = run
    files = _export(["export", "label-studio", uri, "--no-progress"], tmp_path / "ls")
    tasks = json.loads(files["tasks.json"])
    assert len(tasks) == len(rows)
    assert {t["data"]["image"] for t in tasks} == {r["rgb_path"] for r in rows}


def _articles(html: str) -> list[str]:
    return re.findall(r'<article class="rec"[^>]*>', html)


def test_audit_of_a_run_in_s3_writes_its_report_locally(run, tmp_path):
    local, uri, rows = run
    report = _export(["audit", uri, "--all", "--no-progress"], tmp_path / "report")
    html = report["index.html"].decode("utf-8")
    assert len(_articles(html)) == len(rows) and f"<code>{uri}</code>" in html
    assert "No prompt store found" in html  # a run in S3 has no OUT/prompt-store: no crash, keys listed
    overlays = {k: v for k, v in report.items() if k.startswith("img/")}
    assert len(overlays) >= len(rows) and "rgb file not found" not in html  # the images read from S3
    from_local = _export(["audit", str(local), "--all", "--no-progress"], tmp_path / "report")
    assert {k: v for k, v in from_local.items() if k.startswith("img/")} == overlays


def test_audit_of_a_run_in_s3_shows_prompts_from_store(s3_env, tmp_path):
    out, rows = write_run(tmp_path / "local", store=True)
    shutil.move(out / "prompt-store", tmp_path / "store")
    uri = _upload(s3_env, out, f"s3://{BUCKET}/runs/prompts")
    report = _export(["audit", uri, "--all", "--store", str(tmp_path / "store"), "--no-progress"],
                     tmp_path / "report")
    html = report["index.html"].decode("utf-8")
    keys = sum(len(r["prompt_keys"]) for r in rows)
    assert len(_articles(html)) == len(rows)
    assert f"{keys} of {keys} keys found" in html


def test_coco_of_images_in_object_storage_names_them_below_their_uri_root(run, tmp_path):
    local, uri, rows = run
    data = json.loads(_export(["export", "coco", uri, "--no-progress"], tmp_path / "c.json")[""])
    assert data["info"]["image_root"] == f"s3://{BUCKET}/data"  # the URI as it is, its "//" kept
    assert sorted(i["file_name"] for i in data["images"]) == sorted(f"{i}_rgb.jpg" for i in ITEMS)
    given = json.loads(_export(["export", "coco", uri, "--image-root", f"s3://{BUCKET}", "--no-progress"],
                               tmp_path / "c.json")[""])
    assert sorted(i["file_name"] for i in given["images"]) == sorted(f"data/{i}_rgb.jpg" for i in ITEMS)
    res = CliRunner().invoke(app, ["export", "coco", uri, "--image-root", "s3://other-bucket/data",
                                   "--no-progress", "-o", str(tmp_path / "bad.json")])
    assert res.exit_code != 0 and "is not under --image-root s3://other-bucket/data" in res.output
