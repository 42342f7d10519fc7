"""`oval score review OUT REVIEWED`: a run's pseudo-labels scored against its reviewed copy."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from test_audit_records import write_run
from test_review_import import _coco_file
from typer.testing import CliRunner

from schemas.rle import decode_mask
from storage.run_folder import read_records
from tools.cli import app
from tools.score.reviewed import compare
from tools.score.wfb import wfb

runner = CliRunner()


def _reviewed(tmp_path: Path):
    out, rows = write_run(tmp_path)
    masked = [(r["item_id"], r["task"]) for r in rows if r["mask"] is not None]
    drop, fix, poly = masked[0], masked[1], masked[2]
    dest = tmp_path / "reviewed"
    res = runner.invoke(app, ["import", "coco", str(_coco_file(tmp_path, rows, drop, fix, poly)),
                              "--run", str(out), "-o", str(dest)])
    assert res.exit_code == 0, res.output
    return out, dest, rows, masked, drop, fix


def test_scores_follow_the_review(tmp_path: Path) -> None:
    out, dest, rows, masked, drop, fix = _reviewed(tmp_path)
    got = {(r["item_id"], r["task"]): r for r in compare(out, dest)}
    assert set(got) == set(masked)  # records without a mask were not reviewed: not scored
    assert got[drop]["decision"] == "rejected" and got[drop]["iou"] is None
    # An accepted mask is its own truth; a corrected one scores what the reviewer changed.
    accepted = [k for k in masked if got[k]["decision"] == "accepted"]
    assert accepted and all(got[k]["iou"] == 1.0 and abs(got[k]["wfb"] - 1.0) < 1e-9 for k in accepted)
    run = {(r["item_id"], r["task"]): r for r in rows}
    truth = {(r["item_id"], r["task"]): r for r in read_records(dest).to_pylist()}
    pred, true = decode_mask(run[fix]["mask"]).astype(bool), decode_mask(truth[fix]["mask"]).astype(bool)
    want_iou = np.count_nonzero(pred & true) / np.count_nonzero(pred | true)
    assert got[fix]["decision"] == "corrected"
    assert got[fix]["iou"] == want_iou < 1.0
    assert got[fix]["wfb"] == wfb(pred.astype(np.float64), true)


def test_the_command_reports_counts_and_means(tmp_path: Path) -> None:
    out, dest, _, masked, _, _ = _reviewed(tmp_path)
    res = runner.invoke(app, ["score", "review", str(out), str(dest), "-f", "json"])
    assert res.exit_code == 0, res.output
    data = json.loads(res.stdout)["tasks"]["all"]
    assert data["reviewed"] == len(masked) and data["rejected"] == 1 and data["corrected"] == 2
    assert data["accepted"] == len(masked) - 3
    assert data["kept_share"] == (len(masked) - 1) / len(masked)
    assert 0.0 < data["mean_iou"] < 1.0
    table = runner.invoke(app, ["score", "review", str(out), str(dest)])
    assert table.exit_code == 0 and "kept share" in table.stdout


def test_a_review_of_another_run_is_a_usage_error(tmp_path: Path) -> None:
    _, dest, *_ = _reviewed(tmp_path / "a")
    res = runner.invoke(app, ["score", "review", str(tmp_path / "missing"), str(dest)])
    assert res.exit_code == 2 and "error:" in res.output and "missing" in res.output
    other, _ = write_run(tmp_path / "b", n_images=1)  # fewer records than the review holds
    res = runner.invoke(app, ["score", "review", str(other), str(dest)])
    assert res.exit_code == 2 and "lacks" in res.output
