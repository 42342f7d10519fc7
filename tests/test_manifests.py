"""Manifest builders and readers: rows, stable ids, and clear errors naming the file and line."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from manifests.agd20k import build_agd20k_manifest
from manifests.errors import ManifestError
from manifests.folder import build_folder_manifest
from manifests.io import read_manifest, write_manifest
from manifests.umd import build_umd_manifest
from schemas.manifest import MANIFEST_SCHEMA
from schemas.vocab import UMD_INTRINSICS, umd_tasks
from tests.helpers.umd_data import run_oval
from tools.synth.umd import synth_umd


@pytest.fixture(scope="module")
def umd_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("umd") / "part-affordance-dataset"
    synth_umd(root, 6, 1)
    return root


def test_umd_rows_follow_the_split_file(umd_root):
    table = build_umd_manifest(umd_root, "category", "all")
    assert table.schema.equals(MANIFEST_SCHEMA)
    rows = table.to_pylist()
    assert len(rows) == len(list(umd_root.glob("tools/*/*_label.mat")))
    for r in rows:
        category = r["objects"][0]
        assert r["tasks"] == umd_tasks(category)
        assert r["intrinsics"] == list(UMD_INTRINSICS)
        assert r["item_id"].startswith("tools/") and not r["item_id"].endswith("_rgb")
        assert r["label_path"].endswith("_label.mat") and r["depth_path"].endswith("_depth.png")
    train = build_umd_manifest(umd_root, "category", "train")
    test = build_umd_manifest(umd_root, "category", "test")
    assert len(train) + len(test) == len(rows)
    assert set(train["split"].to_pylist()) <= {"train"} and set(test["split"].to_pylist()) <= {"test"}


def test_item_ids_are_stable_across_roots(umd_root, tmp_path):
    copy = tmp_path / "elsewhere"
    shutil.copytree(umd_root, copy)
    a = build_umd_manifest(umd_root)["item_id"].to_pylist()
    b = build_umd_manifest(copy)["item_id"].to_pylist()
    assert a == b and len(set(a)) == len(a)


def test_frames_without_label_are_skipped(umd_root, tmp_path):
    copy = tmp_path / "partial"
    shutil.copytree(umd_root, copy)
    victim = sorted(copy.glob("tools/*/*_label.mat"))[0]
    victim.unlink()
    assert len(build_umd_manifest(copy)) == len(build_umd_manifest(umd_root)) - 1


def test_malformed_split_line_names_file_and_line(umd_root, tmp_path):
    copy = tmp_path / "bad"
    shutil.copytree(umd_root, copy)
    split = copy / "category_split.txt"
    lines = split.read_text().splitlines()
    lines.insert(1, "3 mug_01 extra")
    split.write_text("\n".join(lines) + "\n")
    with pytest.raises(ManifestError, match=r"category_split\.txt:2: malformed split line"):
        build_umd_manifest(copy)


def test_missing_root_or_split_file_is_an_error(umd_root, tmp_path):
    with pytest.raises(ManifestError, match="UMD root not found"):
        build_umd_manifest(tmp_path / "nope")
    copy = tmp_path / "nosplit"
    shutil.copytree(umd_root, copy)
    (copy / "novel_split.txt").unlink()
    with pytest.raises(ManifestError, match=r"split file not found: .*novel_split\.txt"):
        build_umd_manifest(copy, "novel")


def test_cli_errors_exit_2_with_the_file_named(tmp_path):
    res = run_oval(["manifest", "umd", str(tmp_path / "nope"), "-o", str(tmp_path / "m.parquet")])
    assert res.returncode == 2 and "UMD root not found" in res.stderr


def _agd_tree(root, split="Seen"):
    base = root / split / "testset"
    for aff, obj, stem, has_gt in [("cut", "knife", "knife_1", True), ("hold", "knife", "knife_1", True),
                                   ("hold", "cup", "cup_7", True), ("hold", "cup", "cup_8", False)]:
        img_dir = base / "egocentric" / aff / obj
        img_dir.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(img_dir / f"{stem}.jpg"), np.full((30, 40, 3), 128, np.uint8))
        if has_gt:
            gt_dir = base / "GT" / aff / obj
            gt_dir.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(gt_dir / f"{stem}.png"), np.zeros((30, 40), np.uint8))


def test_agd20k_one_row_per_image_and_affordance_with_gt(tmp_path):
    _agd_tree(tmp_path)
    rows = build_agd20k_manifest(tmp_path, "seen").to_pylist()
    ids = sorted(r["item_id"] for r in rows)
    assert ids == [
        "Seen/testset/egocentric/cut/knife/knife_1:cut",
        "Seen/testset/egocentric/hold/cup/cup_7:hold",
        "Seen/testset/egocentric/hold/knife/knife_1:hold",
    ]
    knife_cut = next(r for r in rows if r["item_id"].endswith(":cut"))
    assert knife_cut["objects"] == ["knife"] and knife_cut["tasks"] == ["cut"]
    assert knife_cut["label_path"].endswith("GT/cut/knife/knife_1.png")
    with pytest.raises(ManifestError, match="AGD20K unseen folder not found"):
        build_agd20k_manifest(tmp_path, "unseen")


def test_folder_manifest_pairs_depth(tmp_path):
    for name in ("a", "b"):
        cv2.imwrite(str(tmp_path / f"{name}.png"), np.zeros((8, 8, 3), np.uint8))
    cv2.imwrite(str(tmp_path / "a_depth.png"), np.zeros((8, 8), np.uint16))
    rows = build_folder_manifest(tmp_path, ["mug"], ["grasp"], "_depth.png", [1.0, 1.0, 4.0, 4.0]).to_pylist()
    assert [r["item_id"] for r in rows] == ["a", "b"]
    assert rows[0]["depth_path"].endswith("a_depth.png") and rows[1]["depth_path"] is None
    assert rows[0]["intrinsics"] == [1.0, 1.0, 4.0, 4.0]


def test_csv_and_jsonl_are_read_like_parquet(tmp_path):
    rows = [{"item_id": "x/1", "rgb_path": "img/1.jpg", "tasks": ["grasp", "cut"], "objects": ["knife"]}]
    (tmp_path / "m.jsonl").write_text("\n".join(json.dumps(r) for r in rows) + "\n")
    (tmp_path / "m.csv").write_text('item_id,rgb_path,tasks,objects\nx/1,img/1.jpg,"grasp;cut",knife\n')
    write_manifest(pa.Table.from_pylist(rows), tmp_path / "m.parquet")
    tables = [read_manifest(tmp_path / f"m.{ext}") for ext in ("jsonl", "csv", "parquet")]
    for t in tables:
        r = t.to_pylist()[0]
        assert r["tasks"] == ["grasp", "cut"] and r["objects"] == ["knife"]
        assert r["rgb_path"] == str(tmp_path / "img/1.jpg")  # relative paths resolve against the manifest


def test_reader_errors_name_the_line(tmp_path):
    bad = tmp_path / "m.jsonl"
    bad.write_text('{"item_id": "a", "rgb_path": "x.jpg", "tasks": ["grasp"]}\n{not json}\n')
    with pytest.raises(ManifestError, match=r"m\.jsonl:2: not a JSON object"):
        read_manifest(bad)
    unknown = tmp_path / "u.jsonl"
    unknown.write_text('{"item_id": "a", "rgb_path": "x.jpg", "tasks": ["grasp"], "colour": 1}\n')
    with pytest.raises(ManifestError, match=r"u\.jsonl:1: unknown column"):
        read_manifest(unknown)
    notasks = tmp_path / "n.parquet"
    pq.write_table(pa.Table.from_pylist([{"item_id": "a", "rgb_path": "x.jpg", "tasks": []}]), notasks)
    with pytest.raises(ManifestError, match=r"row 1 \(a\): no tasks"):
        read_manifest(notasks)


def test_a_relative_root_gives_absolute_paths(umd_root, tmp_path, monkeypatch):
    monkeypatch.chdir(umd_root.parent)
    table = build_umd_manifest(umd_root.name)
    out = write_manifest(table, tmp_path / "sub" / "m.parquet")
    for row in read_manifest(out).to_pylist():
        assert row["rgb_path"].startswith("/") and (umd_root / row["rel_path"]).is_file()
        assert (tmp_path / "sub").as_posix() not in row["rgb_path"]


def test_a_task_listed_twice_is_an_error(tmp_path):
    path = tmp_path / "m.jsonl"
    path.write_text('{"item_id": "a", "rgb_path": "x.jpg", "tasks": ["grasp", "grasp"]}\n')
    with pytest.raises(ManifestError, match=r"row 1 \(a\): a task is listed twice"):
        read_manifest(path)


@pytest.mark.parametrize(
    ("name", "text", "message"),
    [
        ("extra.csv", 'item_id,rgb_path,tasks\na,a.jpg,grasp\nb,b.jpg,grasp,stray\n',
         r"extra\.csv:3: 4 cell\(s\), the header has 3"),
        ("quote.csv", 'item_id,rgb_path,tasks\na,a.jpg,grasp\n"b,b.jpg,grasp\nc,c.jpg,grasp\n', r"quote\.csv:3: "),
        ("short.csv", 'item_id,rgb_path,tasks\na,a.jpg\n', r"short\.csv:2: 2 cell\(s\)"),
        ("norgb.csv", 'item_id,rgb_path,tasks\na,,grasp\n', r"norgb\.csv:2: empty rgb_path"),
        ("bad.jsonl", '{"item_id": "a", "rgb_path": "a.jpg", "tasks": ["grasp"]}\n{"item_id": "b",\n',
         r"bad\.jsonl:2: not a JSON object"),
        ("type.jsonl", '{"item_id": "a", "rgb_path": "a.jpg", "tasks": ["grasp"]}\n'
                       '{"item_id": 7, "rgb_path": "b.jpg", "tasks": ["grasp"]}\n', r"type\.jsonl:2: .*wrong type"),
        ("blank.csv", 'item_id,rgb_path,tasks,objects\na,a.jpg,grasp,"   "\n', r"blank\.csv:2: column 'objects'"),
        ("blank2.csv", 'item_id,rgb_path,tasks,objects\na,a.jpg,grasp,"mug; ;cup"\n', r"blank2\.csv:2: column"),
        ("blank.jsonl", '{"item_id": "a", "rgb_path": "a.jpg", "tasks": ["grasp"], "objects": ["mug", " "]}\n',
         r"row 1 \(a\): an empty or whitespace-only object name"),
        ("blanktask.jsonl", '{"item_id": "a", "rgb_path": "a.jpg", "tasks": ["grasp", "  "]}\n',
         r"row 1 \(a\): an empty or whitespace-only task"),
        ("case.csv", 'item_id,rgb_path,tasks\na,a.jpg,grasp\nb,b.jpg,"grasp;Grasp"\n',
         r"case\.csv: row 2 \(b\): task 'Grasp' repeats 'grasp' in another case"),
        ("case.jsonl", '{"item_id": "a", "rgb_path": "a.jpg", "tasks": ["cut", "CUT "]}\n',
         r"row 1 \(a\): task 'CUT '"),
    ],
)
def test_a_malformed_manifest_row_is_an_error_naming_it(tmp_path, name, text, message):
    (tmp_path / name).write_text(text)
    with pytest.raises(ManifestError, match=message):
        read_manifest(tmp_path / name)


def test_manifest_usage_errors_exit_2_on_one_line(tmp_path):
    from tests.helpers.umd_data import run_oval

    bad = tmp_path / "m.csv"
    bad.write_text('item_id,rgb_path,tasks\na,a.jpg,"grasp;Grasp"\n')
    res = run_oval(["label", str(bad), "-o", str(tmp_path / "out"), "--no-progress"])
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert res.stderr.startswith("error: ") and "row 1 (a)" in res.stderr
