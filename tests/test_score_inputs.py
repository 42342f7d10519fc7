"""Work units: naming of prediction files, objects and splits from paths, PNG reading."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from storage.paths import image_id
from tools.score.inputs import Target, load_png, load_prediction, object_of, prediction_path, split_of


def test_prediction_naming():
    assert (
        image_id("Seen/testset/egocentric/cut/knife/knife_001:cut", "cut")
        == "Seen/testset/egocentric/cut/knife/knife_001"
    )
    assert image_id("tools/mug_01/mug_01_00000001", "grasp") == "tools/mug_01/mug_01_00000001"
    assert prediction_path(Path("P"), "tools/mug_01/mug_01_00000001", "wrap-grasp") == Path(
        "P/tools/mug_01/mug_01_00000001/wrap-grasp.png"
    )


def test_object_and_split_from_paths():
    assert object_of("/d/tools/mug_01/mug_01_00000001_label.mat", None) == "mug"
    assert object_of("/d/Seen/testset/GT/cut/knife/knife_000123.png", None) == "knife"
    assert object_of(None, "cup") == "cup"
    assert split_of(None, "Unseen/testset/egocentric/cut/knife/k:cut") == "unseen"
    assert split_of("test", "tools/x") == "test" and split_of(None, "tools/x") == "all"


def test_load_png_scales_by_bit_depth(tmp_path):
    a = np.array([[0, 255], [128, 0]], np.uint8)
    cv2.imwrite(str(tmp_path / "a.png"), a)
    assert np.allclose(load_png(str(tmp_path / "a.png")), a / 255.0)
    b = np.array([[0, 65535], [32768, 0]], np.uint16)
    cv2.imwrite(str(tmp_path / "b.png"), b)
    assert np.allclose(load_png(str(tmp_path / "b.png")), b / 65535.0)
    cv2.imwrite(str(tmp_path / "c.png"), np.zeros((2, 2, 3), np.uint8))
    with pytest.raises(ValueError, match="3 channels"):
        load_png(str(tmp_path / "c.png"))
    (tmp_path / "d.png").write_bytes(b"not a png")
    with pytest.raises(ValueError, match="not a readable image"):
        load_png(str(tmp_path / "d.png"))


def test_load_prediction_checks_size(tmp_path):
    cv2.imwrite(str(tmp_path / "a.png"), np.zeros((4, 6), np.uint8))
    t = Target(task="grasp", status="prediction", png=str(tmp_path / "a.png"))
    assert load_prediction(t, (4, 6)).shape == (4, 6)
    with pytest.raises(ValueError, match="6x4, the GT is 5x5"):
        load_prediction(t, (5, 5))
    assert load_prediction(Target(task="grasp", status="no_part"), (5, 5)) is None
