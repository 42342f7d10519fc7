"""The mask encoder's own run lengths give pycocotools' encoding exactly, and the pixel bounds are the set
pixels' box."""

from __future__ import annotations

import numpy as np
import pytest
from pycocotools import mask as mask_utils

from schemas.rle import decode_mask, encode_mask, pixel_bounds


def _coco(mask: np.ndarray) -> dict:
    rle = mask_utils.encode(np.asfortranarray(mask.astype(np.uint8)))
    return {"size": [int(rle["size"][0]), int(rle["size"][1])], "counts": rle["counts"].decode("ascii")}


def _masks() -> list[np.ndarray]:
    rng = np.random.default_rng(0)
    out = []
    for h, w in [(1, 1), (1, 7), (7, 1), (5, 5), (3, 4), (48, 64)]:
        out += [np.zeros((h, w), bool), np.ones((h, w), bool)]
        out += [rng.random((h, w)) < p for p in (0.01, 0.3, 0.7, 0.99)]
        corner = np.zeros((h, w), bool)
        corner[0, 0] = True
        out.append(corner.copy())
        corner[-1, -1] = True
        out.append(corner)
        across = np.zeros((h, w), bool)  # the last row of a column and the first of the next: one run
        across[-1, 0] = across[0, min(1, w - 1)] = True
        out.append(across)
        holed = np.ones((h, w), bool)
        holed[h // 2, w // 2] = False
        out.append(holed)
    yy, xx = np.ogrid[:120, :160]
    out.append(((yy - 60) ** 2 / 30**2 + (xx - 80) ** 2 / 40**2) < 1)  # a blob, as a part mask is
    return out


@pytest.mark.parametrize("i", range(len(_masks())))
def test_encode_mask_is_pycocotools_encoding(i):
    mask = _masks()[i]
    rle = encode_mask(mask)
    assert rle == _coco(mask)
    assert np.array_equal(decode_mask(rle), mask)


def test_a_non_bool_mask_is_encoded_as_its_0_1_bytes():
    mask = (np.arange(12).reshape(3, 4) % 3 == 0).astype(np.uint8)
    assert encode_mask(mask) == _coco(mask)


def test_pixel_bounds_are_the_set_pixels_box():
    rng = np.random.default_rng(1)
    for _ in range(50):
        mask = rng.random((rng.integers(1, 30), rng.integers(1, 30))) < rng.random() * 0.2
        ys, xs = np.nonzero(mask)
        want = (int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1) if len(xs) else None
        assert pixel_bounds(mask) == want
