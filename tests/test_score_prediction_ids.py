"""`oval score --predictions DIR` never reads outside DIR: ids with `..` or absolute parts are bad predictions."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from test_score_cli import umd_label, write_umd
from typer.testing import CliRunner

from tools.cli import app
from tools.score.inputs import prediction_path

runner = CliRunner()


@pytest.mark.parametrize("item", ["../outside/knife_01_00000001", "tools/../../outside/knife_01_00000001"])
def test_dotdot_ids_are_not_read_and_count_as_bad(tmp_path, item):
    gt = umd_label(0)
    out = write_umd(tmp_path / "umd", {(item, "grasp"): gt == 1}, {item: gt}, tmp_path / "out")
    preds = tmp_path / "work" / "preds"
    preds.mkdir(parents=True)
    # a perfect prediction planted where the traversal would lead
    planted = (preds / item / "grasp.png").resolve()
    planted.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(planted), (gt == 1).astype(np.uint8) * 255)
    assert not planted.is_relative_to(preds.resolve())
    res = runner.invoke(app, ["score", "umd", str(out), "--predictions", str(preds), "-f", "json"])
    assert res.exit_code == 0, res.output
    data = json.loads(res.stdout)
    bad = [p for p in data["problems"] if p["kind"] == "bad_prediction"]
    assert len(bad) == 1 and bad[0]["item_id"] == item and "would leave" in bad[0]["error"]
    assert data["scores"]["tasks"]["grasp"]["mean"] < 0.5  # scored as all zeros, not the planted file


@pytest.mark.parametrize(
    "item, task",
    [("/etc/passwd", "grasp"), ("a//b", "grasp"), ("a/./b", "grasp"), ("a\\..\\b", "grasp"), ("a/b", "../x"),
     ("a/b", "x/y"), ("", "grasp")],
)
def test_prediction_path_refuses_ids_that_leave_the_folder(tmp_path, item, task):
    assert prediction_path(tmp_path, item, task) is None


def test_long_components_are_looked_up_bounded(tmp_path):
    p = prediction_path(tmp_path, "tools/" + "k" * 300, "grasp")
    assert p is not None and p.parent.parent == tmp_path / "tools" and len(p.parent.name) == 120
