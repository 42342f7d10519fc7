"""The weighted F-measure: hand-worked cases, the definition step by step, properties, speed-path exactness."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage
from test_score_reference import EPS, fspecial_gaussian_loops, steps, wfb_reference

from tools.score import wfb as wfb_module
from tools.score.wfb import crop_box, fspecial_gaussian, gaussian_1d, wfb

# 1-D factor of fspecial('gaussian', 7, 5), by hand: exp(-x^2/50) for x = 0, 1, 2, 3.
G = np.array([0.835270, 0.923116, 0.980199, 1.0, 0.980199, 0.923116, 0.835270]) / 6.477170


def one_pixel(h: int, w: int, y: int, x: int) -> np.ndarray:
    gt = np.zeros((h, w), bool)
    gt[y, x] = True
    return gt


# ---- hand-worked cases -------------------------------------------------------------------------


def test_kernel_matches_matlab_fspecial():
    assert np.allclose(gaussian_1d(), G, atol=1e-6)
    assert np.abs(fspecial_gaussian() - fspecial_gaussian_loops()).max() < 1e-17
    assert np.abs(np.outer(gaussian_1d(), gaussian_1d()) - fspecial_gaussian()).max() < 1e-17


def test_perfect_prediction_is_one():
    gt = one_pixel(20, 20, 10, 10)
    # E = 0 everywhere: R = 1, P = n / (eps + n), Q = 2P / (eps + 1 + P)
    assert abs(wfb(gt.astype(float), gt) - 1.0) < 1e-15


def test_empty_prediction_interior_is_zero():
    # E = 1 on the single GT pixel; every pixel's nearest GT pixel is that one, so Et = 1 everywhere,
    # EA = 1 (whole kernel), Ew = 1, TPw = 0 -> P = 0 -> Q = 0.
    gt = one_pixel(20, 20, 10, 10)
    assert wfb(np.zeros((20, 20)), gt) == pytest.approx(0.0, abs=1e-15)


def test_empty_prediction_at_corner_scores_through_zero_padding():
    # GT pixel at (0, 0): EA there only sums the kernel quadrant inside the image,
    # s = ((1 + .980199 + .923116 + .835270) / 6.477170)^2 = 0.333153, so Ew = s < E = 1.
    # TPw = 1 - s, FPw = 0 -> P = (1 - s) / (eps + 1 - s) ~ 1; R = 1 - s = 0.666847
    # Q = 2 R P / (R + P) = 2 * 0.666847 / 1.666847 = 0.800130
    gt = one_pixel(20, 20, 0, 0)
    assert wfb(np.zeros((20, 20)), gt) == pytest.approx(0.800130, abs=2e-6)


def test_false_positive_weighted_by_distance():
    # GT (5, 5), prediction = GT + one FP pixel 2 px away. Et = E[GT] = 0 everywhere -> EA = 0, so Ew is
    # 0 on GT and B = 2 - 0.5^(2/5) = 1.242142 on the FP pixel.
    # TPw = 1, FPw = 1.242142 -> P = 1 / 2.242142 = 0.446003, R = 1 -> Q = 2P / (1 + P) = 0.616877
    gt = one_pixel(11, 11, 5, 5)
    fg = gt.astype(float)
    fg[5, 7] = 1.0
    assert wfb(fg, gt) == pytest.approx(0.616877, abs=2e-6)
    # further away costs more: at distance 4, B = 2 - 0.5^(4/5) = 1.425651 -> P = 1/2.425651 = 0.412260, Q = 0.583831
    fg2 = gt.astype(float)
    fg2[5, 9] = 1.0
    assert wfb(fg2, gt) == pytest.approx(0.583831, abs=2e-6)


def test_continuous_prediction_half_confidence():
    # FG = 0.5 on the GT pixel: E = 0.5 there and Et = 0.5 everywhere, EA = 0.5 -> Ew = 0.5,
    # TPw = 0.5, FPw = 0 -> P = 1, R = 0.5 -> Q = 2 * 0.5 / 1.5 = 2/3
    gt = one_pixel(15, 15, 7, 7)
    fg = np.zeros((15, 15))
    fg[7, 7] = 0.5
    assert wfb(fg, gt) == pytest.approx(2 / 3, abs=1e-12)


# ---- the definition step by step ---------------------------------------------------------------


def test_steps_nearest_gt_index_propagation():
    rng = np.random.default_rng(3)
    gt = rng.random((12, 15)) < 0.08
    gt[0, 0] = True
    fg = rng.random((12, 15)) * (rng.random((12, 15)) < 0.4)
    s = steps(fg, gt)
    ys, xs = np.nonzero(gt)
    for y in range(12):
        for x in range(15):
            iy, ix = s["IDXT"][0][y, x], s["IDXT"][1][y, x]
            assert gt[iy, ix]  # the propagated index is a GT pixel ...
            d = np.sqrt((ys - y) ** 2 + (xs - x) ** 2).min()
            assert np.hypot(iy - y, ix - x) == pytest.approx(d)  # ... at the smallest distance
            assert s["Dst"][y, x] == pytest.approx(d)
            if not gt[y, x]:
                assert s["Et"][y, x] == s["E"][iy, ix]
            else:
                assert s["Et"][y, x] == s["E"][y, x]


def test_steps_b_weighting_and_min():
    rng = np.random.default_rng(4)
    gt = np.zeros((16, 16), bool)
    gt[4:9, 5:11] = True
    fg = (rng.random((16, 16)) < 0.3).astype(float)
    s = steps(fg, gt)
    assert np.all(s["B"][gt] == 1)
    assert np.allclose(s["B"][~gt], 2 - np.exp(np.log(0.5) / 5 * s["Dst"][~gt]))
    assert np.all((s["B"][~gt] >= 1) & (s["B"][~gt] < 2))
    assert np.all(s["MIN_E_EA"][gt] == np.minimum(s["E"], s["EA"])[gt])
    assert np.all(s["MIN_E_EA"][~gt] == s["E"][~gt])
    # the fast implementation reproduces Q from these intermediates
    assert wfb(fg, gt) == pytest.approx(s["Q"], abs=1e-12)
    assert s["Q"] == pytest.approx(2 * s["R"] * s["P"] / (EPS + s["R"] + s["P"]))


def _random_case(rng: np.random.Generator, kind: int) -> tuple[np.ndarray, np.ndarray]:
    h, w = (int(v) for v in rng.integers(8, 48, 2))
    gt = np.zeros((h, w), bool)
    if kind % 3 == 0:
        gt = rng.random((h, w)) < 0.1  # scattered: many equidistant GT pixels (index ties)
    else:
        for _ in range(int(rng.integers(1, 4))):
            y, x = int(rng.integers(0, h)), int(rng.integers(0, w))
            gt[y : y + int(rng.integers(1, 12)), x : x + int(rng.integers(1, 12))] = True
    if not gt.any():
        gt[h // 2, w // 2] = True
    mode = kind % 5
    if mode == 0:
        fg = (rng.random((h, w)) < 0.2).astype(float)
    elif mode == 1:
        fg = np.roll(gt, (int(rng.integers(-4, 5)), int(rng.integers(-4, 5))), (0, 1)).astype(float)
    elif mode == 2:
        fg = rng.random((h, w)) * (rng.random((h, w)) < 0.3)
    elif mode == 3:
        fg = np.zeros((h, w))
        fg[int(rng.integers(0, h)), int(rng.integers(0, w))] = 1.0  # a lone FP, possibly far from GT
    else:
        fg = np.zeros((h, w))
    return fg, gt


@pytest.fixture(params=["scipy", "opencv"])
def nearest_path(request, monkeypatch):
    """Run a test through each exact nearest-GT path (scipy feature transform, OpenCV + offsets)."""
    monkeypatch.setattr(wfb_module, "LARGE_GT", 10**9 if request.param == "scipy" else 0)
    return request.param


def test_fast_equals_definition_on_random_cases(nearest_path):
    rng = np.random.default_rng(7)
    worst = 0.0
    for kind in range(300):
        fg, gt = _random_case(rng, kind)
        worst = max(worst, abs(wfb(fg, gt) - wfb_reference(fg, gt)))
    assert worst < 1e-12


def test_fast_equals_definition_full_frame(nearest_path):
    # a 640x480 frame: object-sized GT near the border, a shifted and noisy prediction
    gt = np.zeros((480, 640), bool)
    gt[300:480, 500:640] = True
    gt[100:140, 50:400] = True
    gt[200:260:3, 200:300:4] = True  # a lattice: many equidistant GT pixels
    fg = np.roll(gt, (7, -5), (0, 1)).astype(float)
    fg[0:30, 0:30] = 0.7
    assert abs(wfb(fg, gt) - wfb_reference(fg, gt)) < 1e-12
    # the longest distances a frame has: GT in one corner, false positives in the opposite one
    gt2 = np.zeros((480, 640), bool)
    gt2[470:480, 630:640] = True
    fg2 = gt2.astype(float)
    fg2[0:5, 0:7] = 1.0
    fg2[0, 300] = 0.4
    assert abs(wfb(fg2, gt2) - wfb_reference(fg2, gt2)) < 1e-12


def test_scipy_tie_rule_is_smallest_column_then_row():
    # The OpenCV path relies on this: among equidistant nearest GT pixels scipy returns the one with the
    # smallest column, then the smallest row. Checked by brute force on scattered GT (many ties).
    rng = np.random.default_rng(2)
    ties = 0
    for _ in range(60):
        gt = rng.random((14, 17)) < rng.uniform(0.03, 0.4)
        if not gt.any():
            continue
        _, (iy, ix) = ndimage.distance_transform_edt(~gt, return_indices=True)
        gy, gx = np.nonzero(gt)
        for y, x in zip(*np.nonzero(~gt), strict=True):
            d2 = (gy - y) ** 2 + (gx - x) ** 2
            best = d2 == d2.min()
            ties += int(best.sum() > 1)
            cands = sorted(zip(gx[best], gy[best], strict=True))  # (column, row)
            assert (ix[y, x], iy[y, x]) == cands[0]
    assert ties > 500


def test_crop_box_covers_gt_margin_and_prediction():
    gt = np.zeros((50, 60), bool)
    gt[20:25, 30:33] = True
    fg = np.zeros((50, 60))
    fg[45, 2] = 0.3
    r0, r1, c0, c1 = crop_box(fg, gt)
    assert (r0, r1, c0, c1) == (17, 46, 2, 36)
    gt2 = np.zeros((50, 60), bool)
    gt2[0:2, 58:60] = True
    assert crop_box(np.zeros((50, 60)), gt2) == (0, 5, 55, 60)  # clipped at the image border


def test_distance_transform_on_crop_is_the_full_image_one():
    # The crop relies on scipy's EDT giving the same nearest index (ties included) on a sub-window.
    rng = np.random.default_rng(11)
    for _ in range(40):
        gt = rng.random((40, 50)) < 0.05
        gt[10, 10] = True
        _, full = ndimage.distance_transform_edt(~gt, return_indices=True)
        r0, r1, c0, c1 = crop_box(np.zeros(gt.shape), gt)
        _, sub = ndimage.distance_transform_edt(~gt[r0:r1, c0:c1], return_indices=True)
        assert np.array_equal(sub[0] + r0, full[0][r0:r1, c0:c1])
        assert np.array_equal(sub[1] + c0, full[1][r0:r1, c0:c1])


# ---- properties --------------------------------------------------------------------------------


@pytest.fixture
def blob() -> np.ndarray:
    gt = np.zeros((60, 80), bool)
    yy, xx = np.mgrid[:60, :80]
    gt[((yy - 30) / 15) ** 2 + ((xx - 40) / 22) ** 2 <= 1] = True
    return gt


def test_property_perfect_is_one(blob):
    assert wfb(blob.astype(float), blob) == pytest.approx(1.0, abs=1e-12)


def test_property_complement_near_zero(blob):
    assert wfb((~blob).astype(float), blob) < 1e-3


def test_property_monotone_in_added_false_positives(blob):
    rng = np.random.default_rng(5)
    fg = blob.astype(float)
    outside = np.flatnonzero(~blob.ravel())
    rng.shuffle(outside)
    prev = wfb(fg, blob)
    for chunk in np.array_split(outside[:600], 30):
        fg.ravel()[chunk] = 1.0
        q = wfb(fg, blob)
        assert q < prev
        prev = q


def test_property_shift_drops_score(blob):
    scores = [wfb(np.roll(blob, s, axis=1).astype(float), blob) for s in (0, 2, 5, 10, 20)]
    assert scores[0] == pytest.approx(1.0)
    assert all(a > b for a, b in zip(scores, scores[1:], strict=False))


# ---- input validation --------------------------------------------------------------------------


def test_rejects_bad_input(blob):
    with pytest.raises(ValueError, match="empty GT"):
        wfb(np.zeros((5, 5)), np.zeros((5, 5), bool))
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        wfb(blob * 2.0, blob)
    with pytest.raises(ValueError, match="one shape"):
        wfb(np.zeros((5, 5)), blob)
    with pytest.raises(ValueError, match="boolean"):
        wfb(blob.astype(float), blob.astype(np.uint8))
