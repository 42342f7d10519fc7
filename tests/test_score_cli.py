"""`oval score`: records and prediction folders in, reports out; bad GT named and counted."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
from scipy.io import savemat
from test_score_reference import wfb_reference
from typer.testing import CliRunner

from schemas.record import new_record, records_table
from schemas.rle import encode_mask
from tools.cli import app
from tools.score.corpus import Settings, score_corpus
from tools.score.inputs import read_records, rows_from_records, units_from_rows

runner = CliRunner()


def umd_label(kind: int) -> np.ndarray:
    gt = np.zeros((48, 64), np.uint8)
    if kind == 0:  # knife: grasp handle, cut blade
        gt[20:26, 5:25] = 1
        gt[21:25, 25:50] = 2
    else:  # mug: grasp handle, contain inside, wrap-grasp body
        gt[10:40, 40:44] = 1
        gt[12:38, 20:40] = 7
        gt[15:35, 24:36] = 4
    return gt


def write_umd(
    root: Path,
    masks: dict[tuple[str, str], np.ndarray | None],
    labels: dict[str, np.ndarray],
    out: Path,
    statuses: dict[tuple[str, str], str] | None = None,
    split: str = "test",
) -> Path:
    """label.mat files under root and one records shard under out, as a run would leave them."""
    rows = []
    for item, label in labels.items():
        p = root / f"{item}_label.mat"
        p.parent.mkdir(parents=True, exist_ok=True)
        savemat(p, {"gt_label": label})
    for (item, task), mask in masks.items():
        rec = new_record(
            {
                "item_id": item,
                "label_path": str(root / f"{item}_label.mat"),
                "source": "umd",
                "split": split,
                "rgb_path": str(root / f"{item}_rgb.jpg"),
            },
            task,
        )
        rec["status"] = (statuses or {}).get((item, task), "ok" if mask is not None else "no_part")
        rec["mask"] = encode_mask(mask) if mask is not None else None
        rows.append(rec)
    (out / "records").mkdir(parents=True, exist_ok=True)
    pq.write_table(records_table(rows), out / "records" / "shard-0.parquet")
    return out


KNIFE = "tools/knife_01/knife_01_00000001"
MUG = "tools/mug_02/mug_02_00000003"


@pytest.fixture
def umd_run(tmp_path: Path) -> tuple[Path, dict]:
    labels = {KNIFE: umd_label(0), MUG: umd_label(1)}
    k, m = labels[KNIFE], labels[MUG]
    masks = {
        (KNIFE, "grasp"): k == 1,
        (KNIFE, "cut"): np.roll(k == 2, 3, axis=1),
        (MUG, "grasp"): m == 1,
        (MUG, "contain"): None,  # a failed record: all zeros
        (MUG, "wrap-grasp"): np.roll(m == 7, 2, axis=0),
    }
    out = write_umd(tmp_path / "umd", masks, labels, tmp_path / "out")
    expect = {
        "grasp": [1.0, 1.0],
        "cut": [wfb_reference(masks[(KNIFE, "cut")].astype(float), k == 2)],
        "contain": [wfb_reference(np.zeros(m.shape), m == 4)],
        "wrap-grasp": [wfb_reference(masks[(MUG, "wrap-grasp")].astype(float), m == 7)],
    }
    return out, expect


def test_umd_json_matches_definition(umd_run):
    out, expect = umd_run
    res = runner.invoke(app, ["score", "umd", str(out), "--format", "json"])
    assert res.exit_code == 0, res.output
    data = json.loads(res.stdout)
    tasks = data["scores"]["tasks"]
    for task, vals in expect.items():
        assert tasks[task]["n"] == len(vals)
        assert tasks[task]["mean"] == pytest.approx(float(np.mean(vals)), abs=1e-12)
    avg = np.mean([np.mean(v) for v in expect.values()])
    assert data["scores"]["average"] == pytest.approx(avg, abs=1e-12)
    assert data["counts"]["by_status"] == {"no_part": 1, "ok": 4}
    assert data["problems"] == []


def test_umd_table_layout_and_formats(umd_run):
    out, _ = umd_run
    text = runner.invoke(app, ["score", "umd", str(out)]).stdout
    lines = text.splitlines()
    assert "GSE" in lines[1] and lines[1].rstrip().endswith("this run")
    labels = [ln.split()[0] for ln in lines[3:11]]
    assert labels == ["Grasp", "W-Grasp", "Cut", "Contain", "Support", "Scoop", "Pound", "Average"]
    assert lines[3].split()[-1] == "1.000"  # grasp scored perfectly on both images
    assert "0.711" in lines[10]  # the paper's OVAL-Prompt average
    rows = list(csv.reader(io.StringIO(runner.invoke(app, ["score", "umd", str(out), "-f", "csv"]).stdout)))
    assert rows[0][0] == "Affordance" and rows[-1][0] == "Average" and len(rows) == 9
    md = runner.invoke(app, ["score", "umd", str(out), "-f", "markdown"]).stdout
    assert "| Grasp | 2 |" in md


def test_umd_by_object_and_chart(umd_run, tmp_path):
    out, expect = umd_run
    chart = tmp_path / "chart.png"
    res = runner.invoke(app, ["score", "umd", str(out), "--by", "object", "-f", "json", "--chart", str(chart)])
    assert res.exit_code == 0, res.output
    by = json.loads(res.stdout)["by"]["object"]
    assert set(by) == {"knife", "mug"}
    assert by["knife"]["tasks"]["cut"]["mean"] == pytest.approx(expect["cut"][0], abs=1e-12)
    assert set(by["mug"]["tasks"]) == {"grasp", "contain", "wrap-grasp"}
    img = cv2.imread(str(chart))
    assert img is not None and img.shape[1] > 800


def test_missing_gt_is_named_counted_and_fails_the_exit_code(umd_run):
    out, _ = umd_run
    Path(rows_from_records(read_records(out))[0]["label_path"]).unlink()  # the knife's label.mat
    res = runner.invoke(app, ["score", "umd", str(out), "-f", "json"])
    assert res.exit_code == 1
    data = json.loads(res.stdout)
    assert [p["kind"] for p in data["problems"]] == ["gt_error"]
    assert data["problems"][0]["item_id"] == KNIFE and "knife_01_00000001_label.mat" in data["problems"][0]["error"]
    assert data["scores"]["tasks"]["grasp"]["n"] == 1  # the mug is still scored
    text = runner.invoke(app, ["score", "umd", str(out)]).stdout
    assert "1 bad or missing GT file(s)" in text and KNIFE in text


def test_missing_record_counts_as_zero_prediction(tmp_path):
    labels = {KNIFE: umd_label(0)}
    out = write_umd(
        tmp_path / "umd",
        {(KNIFE, "grasp"): labels[KNIFE] == 1, (MUG, "cut"): None},
        {**labels, MUG: umd_label(0)},
        tmp_path / "out",
    )
    # KNIFE has no "cut" record although its GT has cut, and cut is a task of the run
    data = json.loads(runner.invoke(app, ["score", "umd", str(out), "-f", "json"]).stdout)
    assert data["counts"]["by_status"]["missing_record"] == 2  # knife:cut, and mug:grasp
    assert data["scores"]["tasks"]["cut"]["n"] == 2


def test_predictions_folder_same_code(umd_run, tmp_path):
    out, expect = umd_run
    preds = tmp_path / "preds"
    k, m = umd_label(0), umd_label(1)
    for item, task, mask in [
        (KNIFE, "grasp", k == 1),
        (KNIFE, "cut", np.roll(k == 2, 3, axis=1)),
        (MUG, "grasp", m == 1),
    ]:
        (preds / item).mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(preds / item / f"{task}.png"), mask.astype(np.uint8) * 255)
    res = runner.invoke(app, ["score", "umd", str(out), "--predictions", str(preds), "-f", "json"])
    assert res.exit_code == 0, res.output
    data = json.loads(res.stdout)
    tasks = data["scores"]["tasks"]
    assert tasks["cut"]["mean"] == pytest.approx(expect["cut"][0], abs=1e-12)
    assert tasks["grasp"]["mean"] == pytest.approx(1.0, abs=1e-12)
    missing = [p for p in data["problems"] if p["kind"] == "missing_prediction"]
    assert {(p["item_id"], p["task"]) for p in missing} == {(MUG, "contain"), (MUG, "wrap-grasp")}
    assert missing[0]["path"].endswith(".png")
    assert tasks["wrap-grasp"]["mean"] == pytest.approx(wfb_reference(np.zeros(m.shape), m == 7), abs=1e-12)


def test_bad_prediction_png_is_reported(umd_run, tmp_path):
    out, _ = umd_run
    preds = tmp_path / "preds"
    (preds / KNIFE).mkdir(parents=True)
    cv2.imwrite(str(preds / KNIFE / "grasp.png"), np.zeros((10, 10), np.uint8))  # wrong size
    data = json.loads(runner.invoke(app, ["score", "umd", str(out), "--predictions", str(preds), "-f", "json"]).stdout)
    bad = [p for p in data["problems"] if p["kind"] == "bad_prediction"]
    assert len(bad) == 1 and "10x10" in bad[0]["error"] and "64x48" in bad[0]["error"]


def test_usage_errors(tmp_path):
    res = runner.invoke(app, ["score", "umd", str(tmp_path)])
    assert res.exit_code == 2 and "no records found" in res.output
    res = runner.invoke(app, ["score", "umd", str(tmp_path), "--protocol", "matlab"])
    assert res.exit_code == 2 and "full, myers" in res.output
    res = runner.invoke(app, ["score", "umd", "--manifest", str(tmp_path / "m.parquet")])
    assert res.exit_code == 2 and "--predictions" in res.output


def test_parallel_equals_serial(umd_run):
    out, _ = umd_run
    inputs = units_from_rows(rows_from_records(read_records(out)), True, tasks=None)
    units = inputs.units * 20  # 40 units -> several chunks over 2 processes
    serial = score_corpus(units, Settings("umd"), workers=1)
    parallel = score_corpus(units, Settings("umd"), workers=2, chunk=4)
    key = lambda r: (r["item_id"], r["task"], r["WFb"])  # noqa: E731
    assert sorted(map(key, serial.rows)) == sorted(map(key, parallel.rows))
    assert len(parallel.rows) == 20 * 5  # 5 scored (image, task) pairs per copy


# ---- AGD20K ----------------------------------------------------------------------------------------


def write_agd(root: Path, out: Path) -> dict[str, tuple[np.ndarray, np.ndarray | None]]:
    """Three test images (two seen, one unseen) with GT heatmaps and record masks."""
    yy, xx = np.mgrid[:60, :80]
    cases = {}
    rows = []
    for i, (split, aff, obj) in enumerate(
        [("Seen", "cut", "knife"), ("Seen", "hold", "cup"), ("Unseen", "cut", "knife")]
    ):
        g = np.exp(-((yy - 30 - 3 * i) ** 2 + (xx - 40) ** 2) / (2 * 8.0**2))
        gt = np.round(255 * g).astype(np.uint8)
        stem = f"{obj}_{i:06d}"
        gt_path = root / split / "testset" / "GT" / aff / obj / f"{stem}.png"
        gt_path.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(gt_path), gt)
        mask = (g > 0.4) if i != 1 else None
        item = f"{split}/testset/egocentric/{aff}/{obj}/{stem}:{aff}"
        rec = new_record(
            {
                "item_id": item,
                "label_path": str(gt_path),
                "source": "agd20k",
                "split": split.lower(),
                "rgb_path": str(gt_path),
            },
            aff,
        )
        rec["status"] = "ok" if mask is not None else "no_object"
        rec["mask"] = encode_mask(mask) if mask is not None else None
        rows.append(rec)
        cases[item] = (gt, mask)
    (out / "records").mkdir(parents=True, exist_ok=True)
    pq.write_table(records_table(rows), out / "records" / "shard-0.parquet")
    return cases


def test_agd20k_split_table_and_sigma_sweep(tmp_path):
    from tools.score.saliency import mask_to_heatmap, scores

    cases = write_agd(tmp_path / "AGD20K", tmp_path / "out")
    res = runner.invoke(app, ["score", "agd20k", str(tmp_path / "out"), "--heatmap-sigma", "0,6", "-f", "json"])
    assert res.exit_code == 0, res.output
    data = json.loads(res.stdout)
    got = {(e["split"], e["sigma"]): e for e in data["scores"]}
    assert set(got) == {("seen", 0.0), ("seen", 6.0), ("unseen", 0.0), ("unseen", 6.0)}
    for sigma in (0.0, 6.0):
        per = {"seen": [], "unseen": []}
        for item, (gt, mask) in cases.items():
            pred = np.zeros(gt.shape) if mask is None else mask_to_heatmap(mask, sigma)
            per["unseen" if item.startswith("Unseen") else "seen"].append(scores(pred, gt, "locate"))
        for split, vals in per.items():
            for m in ("KLD", "SIM", "NSS"):
                assert got[(split, sigma)][m] == pytest.approx(np.mean([v[m] for v in vals]), abs=1e-12)
    assert got[("seen", 0.0)]["n"] == 2 and got[("seen", 0.0)]["constant_predictions"] == 1
    assert got[("unseen", 6.0)]["KLD"] < got[("unseen", 0.0)]["KLD"]  # smoothing the mask lowers KLD
    text = runner.invoke(app, ["score", "agd20k", str(tmp_path / "out"), "--variant", "extension"]).stdout
    assert "LOCATE" in text and "this run" in text and "10.649" in text


def test_agd20k_by_object_and_predictions_from_manifest(tmp_path):
    from manifests.io import write_manifest
    from schemas.manifest import MANIFEST_SCHEMA

    cases = write_agd(tmp_path / "AGD20K", tmp_path / "out")
    res = runner.invoke(app, ["score", "agd20k", str(tmp_path / "out"), "--by", "object", "-f", "json"])
    objs = {(e["split"], e["object"]) for e in json.loads(res.stdout)["by"]["object"]}
    assert objs == {("seen", "knife"), ("seen", "cup"), ("unseen", "knife")}
    # Another method's heatmaps, scored with the GT of a manifest: a perfect copy of the GT
    preds = tmp_path / "preds"
    rows = []
    for item, (gt, _) in cases.items():
        image, aff = item.rsplit(":", 1)
        (preds / image).mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(preds / image / f"{aff}.png"), gt)
        gt_path = tmp_path / "AGD20K" / image.replace("egocentric", "GT")
        rows.append(
            {
                "item_id": item,
                "rgb_path": "x.jpg",
                "label_path": f"{gt_path}.png",
                "tasks": [aff],
                "split": image.split("/")[0].lower(),
                "source": "agd20k",
            }
        )
    import pyarrow as pa

    write_manifest(pa.Table.from_pylist(rows, schema=MANIFEST_SCHEMA), tmp_path / "m.parquet")
    res = runner.invoke(
        app,
        [
            "score",
            "agd20k",
            "--manifest",
            str(tmp_path / "m.parquet"),
            "--predictions",
            str(preds),
            "--variant",
            "extension",
            "-f",
            "json",
        ],
    )
    assert res.exit_code == 0, res.output
    for e in json.loads(res.stdout)["scores"]:
        assert e["SIM"] == pytest.approx(1.0, abs=1e-6) and e["KLD"] == pytest.approx(0.0, abs=1e-6)


def test_split_filter_and_nothing_to_score(umd_run, tmp_path):
    out, _ = umd_run
    res = runner.invoke(app, ["score", "umd", str(out), "--split", "test", "-f", "json"])
    assert res.exit_code == 0 and json.loads(res.stdout)["counts"]["scored"] == 5
    res = runner.invoke(app, ["score", "umd", str(out), "--split", "train"])
    assert res.exit_code == 2 and "nothing to score" in res.output and "split 'test'" in res.output
    res = runner.invoke(app, ["score", "umd", "--manifest", str(tmp_path / "nope.parquet"), "--predictions", str(out)])
    assert res.exit_code == 2 and "manifest not found" in res.output
