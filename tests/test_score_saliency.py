"""AGD20K metrics and each published script's preprocessing, on hand-worked cases."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tools.score import saliency
from tools.score.saliency import kld, mask_to_heatmap, nss, prepare, scores, sim

E12 = 1e-12


def flat(*v: float) -> np.ndarray:
    return np.array(v, dtype=np.float64).reshape(2, 2)


# ---- metric bodies -------------------------------------------------------------------------------


def test_identical_maps():
    p = flat(1, 0, 0, 0)
    # p = q = [1, 0, 0, 0] / (1 + eps): KLD = log(1 / (1 + eps) + eps) ~ 0, SIM = 1
    assert kld(p, p) == pytest.approx(0.0, abs=1e-11)
    assert sim(p, p) == pytest.approx(1.0, abs=1e-11)
    # NSS: mean .25, population std sqrt(.25 * .75) -> s(0,0) = .75 / .4330127 = sqrt(3); one fixation
    assert nss(p, p) == pytest.approx(math.sqrt(3) / (1 + 4 * E12), rel=1e-12)


def test_disjoint_maps():
    p, q = flat(0, 1, 0, 0), flat(1, 0, 0, 0)
    # KLD = 1 * log(1 / (0 + 1e-12) + 1e-12) = log(1e12) = 27.631021
    assert kld(p, q) == pytest.approx(27.631021, abs=1e-6)
    assert sim(p, q) == 0.0
    assert nss(p, q) == pytest.approx(-1 / math.sqrt(3), rel=1e-9)  # (0 - .25) / .4330127


def test_half_overlap():
    p, q = flat(1, 1, 0, 0), flat(1, 0, 0, 0)
    assert kld(p, q) == pytest.approx(math.log(2), abs=1e-9)  # q = 1 where p = .5
    assert sim(p, q) == pytest.approx(0.5, abs=1e-12)
    assert nss(p, q) == pytest.approx(1.0, rel=1e-9)  # mean .5, std .5, s = 1 on the fixation


def test_nss_fixation_threshold_and_denominators():
    pred = flat(1, 0, 0, 0)
    gt = flat(1.0, 0.1, 0.11, 0.0)  # min-max keeps these; > 0.1 strictly: pixels 0 and 2 are fixations
    s = np.array([math.sqrt(3), -1 / math.sqrt(3), -1 / math.sqrt(3), -1 / math.sqrt(3)])
    total = s[0] + s[2]
    assert nss(pred, gt, per_pixel_eps=True) == pytest.approx(total / (2 + 4 * E12), rel=1e-12)
    assert nss(pred, gt, per_pixel_eps=False) == pytest.approx(total / (2 + E12), rel=1e-12)


def test_nss_of_constant_prediction_is_zero():
    assert nss(np.zeros((3, 3)), np.eye(3)) == 0.0


# ---- variants' preprocessing ------------------------------------------------------------------------


def test_extension_resizes_prediction_to_gt_size():
    # GT 4x4 with one hot pixel; a 2x2 prediction [[1, 0], [0, 0]] is resized (cv2 bilinear, half-pixel
    # centres, clamped) to 4x4: both axes get weights [1, .75, .25, 0], so the map is their outer product.
    gt = np.zeros((4, 4), np.uint8)
    gt[0, 0] = 255
    pred = flat(1, 0, 0, 0)
    p = prepare(pred, gt, "extension")
    w = np.array([1, 0.75, 0.25, 0])
    assert p.pred.shape == (4, 4)
    assert np.allclose(p.pred, np.outer(w, w) / (1 + E12))
    assert np.array_equal(p.gt, gt / 255.0)
    # sum = 2 * 2 = 4 -> p(0,0) = .25: KLD = log 4, SIM = .25
    # NSS: mean = 4/16 = .25, E[x^2] = 1.625^2 / 16 = .1650391, std = sqrt(.1650391 - .0625) = .3202172,
    # s(0,0) = .75 / .3202172 = 2.342160, one fixation, denominator 1 + 1e-12
    out = scores(pred, gt, "extension")
    assert out["KLD"] == pytest.approx(math.log(4), abs=1e-9)
    assert out["SIM"] == pytest.approx(0.25, abs=1e-9)
    assert out["NSS"] == pytest.approx(2.342160, abs=1e-6)


def _blocks(size: int, gt_block: int, pred_block: int) -> tuple[np.ndarray, np.ndarray]:
    gt = np.zeros((size, size), np.uint8)
    gt[:gt_block, :gt_block] = 255
    pred = np.zeros((size, size))
    pred[:pred_block, :pred_block] = 1.0
    return pred, gt


@pytest.mark.parametrize("variant", ["locate", "crossview"])
def test_224_variants_resize_both_to_224(variant):
    # 448 -> 224 bilinear averages 2x2 pixel pairs exactly: the 2x2 GT block becomes one pixel (1.0) and
    # the 4x4 prediction block a 2x2 block. p = .25 on 4 pixels, q = 1 on one of them:
    # KLD = log 4, SIM = .25; NSS: N = 224^2, mean 4/N, std sqrt(4/N - 16/N^2), s = (1 - 4/N) / std,
    # denominator sum(fix + 1e-12) = 1 + N * 1e-12.
    pred, gt = _blocks(448, 2, 4)
    p = prepare(pred, gt, variant)
    assert p.pred.shape == p.gt.shape == (224, 224)
    assert p.gt[0, 0] == pytest.approx(1.0) and p.gt.sum() == pytest.approx(1.0)
    assert p.pred[:2, :2].min() == pytest.approx(1.0, abs=1e-9) and p.pred.sum() == pytest.approx(4.0, abs=1e-8)
    n = 224 * 224
    out = scores(pred, gt, variant)
    assert out["KLD"] == pytest.approx(math.log(4), abs=1e-9)
    assert out["SIM"] == pytest.approx(0.25, abs=1e-9)
    expect_nss = (1 - 4 / n) / math.sqrt(4 / n - 16 / n**2) / (1 + n * E12)
    assert out["NSS"] == pytest.approx(expect_nss, rel=1e-9)


def test_min_max_eps_differs_between_variants():
    pred = np.full((224, 224), 0.25)
    pred[0, 0] = 0.75  # range 0.5
    gt = np.zeros((224, 224), np.uint8)
    gt[0, 0] = 255
    assert prepare(pred, gt, "locate").pred[0, 0] == 0.5 / (0.5 + 1e-10)
    assert prepare(pred, gt, "crossview").pred[0, 0] == 1.0
    assert prepare(pred, gt, "extension").pred[0, 0] == 0.5 / (0.5 + 1e-12)


@pytest.mark.parametrize("variant", saliency.VARIANTS)
def test_constant_prediction_is_flagged_and_finite(variant):
    gt = np.zeros((30, 40), np.uint8)
    gt[5:10, 5:10] = 200
    p = prepare(np.zeros((30, 40)), gt, variant)
    assert p.constant_prediction and not p.pred.any()
    out = scores(np.zeros((30, 40)), gt, variant)
    assert out["SIM"] == 0.0 and out["NSS"] == 0.0
    # every q meets p = 0: KLD = sum q log(q / 1e-12) = log(1e12) - H(q), H the entropy of q
    q = p.gt / p.gt.sum()
    entropy = -float(np.sum(q[q > 0] * np.log(q[q > 0])))
    assert out["KLD"] == pytest.approx(math.log(1e12) - entropy, rel=1e-9)
    if variant == "extension":  # native size: q is uniform on the 25 GT pixels
        assert out["KLD"] == pytest.approx(math.log(1e12) - math.log(25), rel=1e-9)


def test_unknown_variant():
    with pytest.raises(ValueError, match="unknown AGD20K variant"):
        prepare(np.zeros((4, 4)), np.zeros((4, 4), np.uint8), "nope")


# ---- heatmap smoothing -----------------------------------------------------------------------------


def test_heatmap_sigma_zero_is_identity_and_smoothing_keeps_mass():
    m = np.zeros((50, 50))
    m[20:30, 20:30] = 1
    assert np.array_equal(mask_to_heatmap(m, 0), m)
    h = mask_to_heatmap(m, 3)
    assert h.sum() == pytest.approx(m.sum(), rel=1e-6)  # interior: the kernel sums to 1
    assert h.max() < 1 and h[25, 25] > h[20, 20] > h[17, 17] > 0
    with pytest.raises(ValueError):
        mask_to_heatmap(m, -1)


def test_smoothing_a_binary_mask_lowers_kld_against_a_heatmap_gt():
    # An AGD20K-like GT: a Gaussian blob; the prediction: the blob's binary mask (as OVAL-Prompt gives).
    yy, xx = np.mgrid[:240, :320]
    g = np.exp(-((yy - 120) ** 2 + (xx - 160) ** 2) / (2 * 25.0**2))
    gt = np.round(255 * g).astype(np.uint8)
    mask = (g > 0.3).astype(float)
    k = {s: scores(mask_to_heatmap(mask, s), gt, "locate")["KLD"] for s in (0, 8, 16)}
    # Raw: GT mass outside the mask meets p = 0 and costs q * log(q / 1e-12) each -> a large KLD
    assert k[0] > 4
    assert k[16] < k[8] < k[0] and k[16] < 0.5
