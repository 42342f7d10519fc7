"""Bad inputs become records with a status and an error, and the rest of the run is intact."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from scipy.io import savemat

from manifests.io import read_manifest
from storage.run_folder import read_records
from tests.helpers.umd_data import make_umd, run_oval

ARGS = ["--detector", "gt", "--segmenter", "gt", "--grounding", "table:builtin", "--grasp", "none", "--no-progress"]


@pytest.fixture(scope="module")
def broken(tmp_path_factory):
    """A manifest of 8 good items plus one item per kind of breakage (as JSONL)."""
    folder = tmp_path_factory.mktemp("bad")
    root, manifest = make_umd(folder, scenes=9, seed=11)
    rows = read_manifest(manifest).to_pylist()
    bad_dir = folder / "bad"
    bad_dir.mkdir()

    def clone(row, name):
        new = dict(row, item_id=f"bad/{name}")
        for col in ("rgb_path", "depth_path", "label_path"):
            dst = bad_dir / f"{name}_{col}{'.jpg' if col == 'rgb_path' else '.png' if col == 'depth_path' else '.mat'}"
            shutil.copy(row[col], dst)
            new[col] = str(dst)
        return new

    base = rows[0]
    corrupt = clone(base, "corrupt_jpeg")
    with open(corrupt["rgb_path"], "r+b") as fh:
        fh.write(b"\x00" * 64)  # the JPEG header is gone
    missing_depth = clone(base, "missing_depth")
    missing_depth["depth_path"] = str(bad_dir / "nowhere_depth.png")
    wrong_depth = clone(base, "wrong_depth")
    import cv2

    cv2.imwrite(wrong_depth["depth_path"], np.zeros((240, 320), np.uint16))
    truncated = clone(base, "truncated_label")
    data = open(truncated["label_path"], "rb").read()
    open(truncated["label_path"], "wb").write(data[: len(data) // 3])
    unknown = clone(base, "unknown_label")
    label = np.zeros((480, 640), np.uint8)
    label[100:200, 100:200] = 9
    savemat(unknown["label_path"], {"gt_label": label})
    bad_rows = [corrupt, missing_depth, wrong_depth, truncated, unknown]
    path = folder / "manifest.jsonl"
    with path.open("w") as fh:
        for row in rows[1:] + bad_rows:
            fh.write(json.dumps(row) + "\n")
    return path, {r["item_id"] for r in rows[1:]}, bad_rows


def test_each_bad_item_is_a_bad_input_record_and_the_rest_are_ok(broken, tmp_path):
    manifest, good_ids, bad_rows = broken
    out = tmp_path / "out"
    res = run_oval(["label", str(manifest), "-o", str(out), *ARGS])
    assert res.returncode == 1, res.stderr[-2000:]  # some items failed, the run finished
    records = {r["item_id"]: r for r in read_records(out).to_pylist()}
    assert good_ids <= set(records)
    assert all(records[i]["status"] == "ok" for i in good_ids)
    expect = {
        "bad/corrupt_jpeg": "not a readable image",
        "bad/missing_depth": "depth file not found",
        "bad/wrong_depth": "is 320x240, the rgb is 640x480",
        "bad/truncated_label": "cannot be read",
        "bad/unknown_label": "unknown label id(s) [9]",
    }
    for item_id, text in expect.items():
        rec = records[item_id]
        assert rec["status"] == "bad_input", (item_id, rec["error"])
        assert text in rec["error"], (item_id, rec["error"])
    # the error names the file
    assert "nowhere_depth.png" in records["bad/missing_depth"]["error"]
    summary = json.loads((out / "run.json").read_text())
    assert summary["records"]["by_status"]["bad_input"] == sum(len(r["tasks"]) for r in bad_rows)


def test_empty_manifest_is_a_usage_error(tmp_path):
    path = tmp_path / "empty.jsonl"
    path.write_text("")
    res = run_oval(["label", str(path), "-o", str(tmp_path / "out"), *ARGS])
    assert res.returncode == 2
    assert "empty" in res.stderr and str(path) in res.stderr
    assert not (tmp_path / "out").exists()


def test_duplicate_ids_are_a_usage_error_naming_the_rows(broken, tmp_path):
    manifest, _, _ = broken
    lines = manifest.read_text().splitlines()
    dup = tmp_path / "dup.jsonl"
    dup.write_text("\n".join([*lines, lines[0]]) + "\n")
    res = run_oval(["label", str(dup), "-o", str(tmp_path / "out"), *ARGS])
    assert res.returncode == 2
    assert "duplicate item_id" in res.stderr and str(dup) in res.stderr


def test_unknown_config_key_is_a_usage_error_naming_it(broken, tmp_path):
    manifest, _, _ = broken
    cfg = tmp_path / "run.toml"
    cfg.write_text('[run]\nworkerz = 2\n')
    res = run_oval(["label", str(manifest), "-o", str(tmp_path / "out"), "--config", str(cfg)])
    assert res.returncode == 2
    assert "[run] unknown key 'workerz'" in res.stderr
