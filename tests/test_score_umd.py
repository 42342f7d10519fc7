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
    # imcrop keeps one more row and column at the bottom and right than the tight box
    box = (slice(rows.min(), rows.max() + 2), slice(cols.min(), cols.max() + 2))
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


def test_imcrop_keeps_one_more_row_and_column_than_the_tight_box():
    gt = np.zeros((20, 30), np.uint8)
    gt[3:7, 5:12] = 1  # rows 3..6, cols 5..11 (zero-based)
    assert umd.get_bbf(gt) == (5.5, 3.5, 7.0, 4.0)  # regionprops [x y w h], 1-based half-pixel corners
    assert umd.myers_box(gt) == (slice(3, 8), slice(5, 13))  # (h+1) x (w+1) pixels


def test_imcrop_is_clipped_at_the_bottom_right_edge():
    gt = np.zeros((20, 30), np.uint8)
    gt[15:20, 22:30] = 2  # touches the bottom and right edges
    assert umd.myers_box(gt) == (slice(15, 20), slice(22, 30))
    gt2 = np.zeros((20, 30), np.uint8)
    gt2[0:4, 0:3] = 1  # touches the top-left corner: nothing to clip there, one more at bottom/right
    assert umd.myers_box(gt2) == (slice(0, 5), slice(0, 4))
    full = np.ones((20, 30), np.uint8)
    assert umd.myers_box(full) == (slice(0, 20), slice(0, 30))


def test_union_of_regionprops_boxes_spans_every_component():
    gt = np.zeros((40, 40), np.uint8)
    gt[2:5, 30:33] = 1
    gt[20:25, 4:8] = 2
    assert umd.get_bbf(gt) == (4.5, 2.5, 29.0, 23.0)
    assert umd.myers_box(gt) == (slice(2, 26), slice(4, 34))


def test_imcrop_arithmetic_on_general_rectangles():
    # imcrop.m's rounding (halves away from zero) on rectangles that are not on half pixels
    assert umd.imcrop_slices((10, 10), (2.4, 1.5, 3.2, 2.0)) == (slice(1, 4), slice(1, 6))
    assert umd.matlab_round(2.5) == 3 and umd.matlab_round(3.5) == 4 and umd.matlab_round(-0.5) == -1
    assert umd.imcrop_slices((10, 10), (11.0, 1.0, 2.0, 2.0)) is None  # wholly outside
    assert umd.imcrop_slices((10, 10), (-3.0, -3.0, 5.0, 5.0)) == (slice(0, 2), slice(0, 2))


def test_myers_score_uses_the_imcrop_box_at_the_border():
    # the object touches the bottom-right edge of the Myers view: the crop is clipped there
    gt = np.zeros((480, 640), np.uint8)
    gt[400:470, 500:590] = 1
    pred = np.roll(gt == 1, (2, 3), axis=(0, 1)).astype(float)
    out = umd.score_image({"grasp": pred}, gt, "myers")
    g = umd.myers_view(gt)
    rows, cols = np.nonzero(g > 0)
    assert rows.max() == g.shape[0] - 1 and cols.max() == g.shape[1] - 1
    box = (slice(rows.min(), g.shape[0]), slice(cols.min(), g.shape[1]))
    assert out["grasp"] == pytest.approx(wfb_reference(umd.myers_view(pred)[box], g[box] == 1), abs=1e-12)
