"""UMD protocols on one image: which pixels are scored and how (full image, Myers crop)."""

from __future__ import annotations

import numpy as np
import pytest
from test_score_reference import wfb_reference

from tools.score import umd
from tools.score.wfb import wfb


def label_map() -> np.ndarray:
    """A 480x640 UMD-like label map: a knife with grasp (1) handle and cut (2) blade."""
    gt = np.zeros((480, 640), np.uint8)
    gt[200:230, 150:300] = 1
    gt[205:225, 300:480] = 2
    return gt


def test_myers_view_crop_and_nearest_half():
    x = np.arange(480 * 640).reshape(480, 640)
    v = umd.myers_view(x)
    assert v.shape == (215, 285)
    # MATLAB rows 40:469, cols 20:589 -> zero-based 39.., 19..; nearest 0.5x keeps the 2nd, 4th, ... pixel
    assert v[0, 0] == x[40, 20]
    assert v[1, 2] == x[42, 24]
    assert v[-1, -1] == x[468, 588]


def test_full_protocol_perfect_and_absent_tasks():
    gt = label_map()
    preds = {"grasp": (gt == 1).astype(float), "cut": (gt == 2).astype(float), "scoop": None}
    out = umd.score_image(preds, gt, "full")
    assert out["grasp"] == pytest.approx(1.0) and out["cut"] == pytest.approx(1.0)
    assert out["scoop"] is None  # not in this GT: the protocol does not score it


def test_full_protocol_is_wfb_of_pred_against_gt_eq_k():
    gt = label_map()
    grasp = np.roll(gt == 1, 6, axis=1).astype(float)
    out = umd.score_image({"grasp": grasp, "cut": None}, gt, "full")
    assert out["grasp"] == pytest.approx(wfb_reference(grasp, gt == 1), abs=1e-12)
    assert out["cut"] == pytest.approx(wfb_reference(np.zeros(gt.shape), gt == 2), abs=1e-12)


def test_no_leak_between_affordances():
    # The MATLAB script keeps one per-image array across affordances; here a task's score depends only
    # on its own prediction.
    gt = label_map()
    grasp = (gt == 1).astype(float)
    a = umd.score_image({"grasp": grasp, "cut": None}, gt)["grasp"]
    b = umd.score_image({"grasp": grasp, "cut": np.ones(gt.shape)}, gt)["grasp"]
    c = umd.score_image({"cut": np.ones(gt.shape), "grasp": grasp}, gt)["grasp"]
    assert a == b == c


def test_myers_protocol_scores_the_cropped_box():
    gt = label_map()
    pred = np.roll(gt == 2, (3, -4), axis=(0, 1)).astype(float) * 0.8  # a continuous map
    out = umd.score_image({"cut": pred}, gt, "myers")
    g = umd.myers_view(gt)
    rows, cols = np.nonzero(g > 0)
    box = (slice(rows.min(), rows.max() + 1), slice(cols.min(), cols.max() + 1))
    expect = wfb_reference(umd.myers_view(pred)[box], g[box] == 2)
    assert out["cut"] == pytest.approx(expect, abs=1e-12)
    assert out["cut"] != pytest.approx(wfb(pred, gt == 2))  # the crop changes the number


def test_myers_protocol_affordance_outside_crop_is_not_scored():
    gt = np.zeros((480, 640), np.uint8)
    gt[0:20, 0:30] = 1  # entirely outside rows 40..469
    assert umd.score_image({"grasp": None}, gt, "myers") == {"grasp": None}


def test_rejects_bad_inputs():
    gt = label_map()
    with pytest.raises(ValueError, match="not a UMD affordance"):
        umd.score_image({"hold": None}, gt)
    with pytest.raises(ValueError, match="protocol"):
        umd.score_image({"grasp": None}, gt, "matlab")
    with pytest.raises(ValueError, match="GT is 640x480"):
        umd.score_image({"grasp": np.zeros((10, 10))}, gt)
