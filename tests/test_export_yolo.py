"""`oval export yolo-seg`: Ultralytics-style parsing of the label files gives the masks back."""

from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from schemas.record import new_record, records_table
from schemas.rle import encode_mask
from tools.cli import app
from tools.export.yolo import export_yolo_seg

H, W = 60, 80


def _shapes(i: int) -> dict[str, np.ndarray]:
    grasp = np.zeros((H, W), np.uint8)
    cv2.circle(grasp, (20 + 3 * i, 30), 9, 1, -1)
    contain = np.zeros((H, W), np.uint8)
    contain[5:25, 45:70] = 1
    contain[25:50, 45:52] = 1  # an L shape
    if i % 2:
        contain[52:58, 2:10] = 1  # a second piece
    return {"grasp": grasp.astype(bool), "contain": contain.astype(bool)}


def _run(tmp_path: Path, n: int = 4) -> tuple[Path, list[dict]]:
    img_dir = tmp_path / "umd" / "tools"
    rows = []
    for i in range(n):
        item = f"tools/mug_0{i}/mug_0{i}_00000001"
        rgb = tmp_path / "umd" / f"{item}_rgb.jpg"
        rgb.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(rgb), np.full((H, W, 3), 100, np.uint8))
        for task, mask in _shapes(i).items():
            rec = new_record(
                {"item_id": item, "source": "umd", "rgb_path": str(rgb), "split": "test" if i == 0 else "train"},
                task,
            )
            rec.update(status="ok", mask=encode_mask(mask), image_width=W, image_height=H)
            rows.append(rec)
    rec = new_record({"item_id": "tools/x/y", "source": "umd", "rgb_path": str(img_dir / "y.jpg")}, "grasp")
    rec.update(status="no_part")  # no mask: not exported
    rows.append(rec)
    out = tmp_path / "out"
    (out / "records").mkdir(parents=True)
    pq.write_table(records_table(rows), out / "records" / "shard-0.parquet")
    return out, rows


def parse_yolo_seg_labels(label_file: Path, h: int, w: int) -> dict[int, np.ndarray]:
    """Ultralytics-style reading of a segmentation label file: `class x1 y1 ...` normalised polygons,
    denormalised and filled (as its polygon2mask does with cv2.fillPoly), one union mask per class."""
    out: dict[int, np.ndarray] = {}
    for line in label_file.read_text().splitlines():
        vals = line.split()
        cls, xy = int(vals[0]), np.array(vals[1:], dtype=np.float64).reshape(-1, 2)
        assert len(xy) >= 3 and (xy >= 0).all() and (xy <= 1).all()
        pts = np.round(xy * [w, h]).astype(np.int32)
        canvas = out.setdefault(cls, np.zeros((h, w), np.uint8))
        cv2.fillPoly(canvas, [pts], 1)
    return {k: v.astype(bool) for k, v in out.items()}


def img2label_path(img: str) -> str:
    """Ultralytics' rule: the last /images/ becomes /labels/, the extension .txt."""
    sa, sb = f"{os.sep}images{os.sep}", f"{os.sep}labels{os.sep}"
    return sb.join(img.rsplit(sa, 1)).rsplit(".", 1)[0] + ".txt"


def test_labels_rasterise_back_to_the_masks(tmp_path):
    yaml = pytest.importorskip("yaml")
    out, rows = _run(tmp_path)
    dest = tmp_path / "yolo"
    summary = export_yolo_seg(out, dest)
    assert summary["images"] == 4 and summary["splits"] == ["test", "train"] and summary["names"] == "umd"
    cfg = yaml.safe_load((dest / "dataset.yaml").read_text())
    assert cfg["path"] == str(dest.resolve()) and cfg["train"] == "images/train" and cfg["val"] == "images/test"
    assert cfg["names"] == {0: "grasp", 1: "cut", 2: "scoop", 3: "contain", 4: "pound", 5: "support", 6: "wrap-grasp"}
    kernel = np.ones((3, 3), np.uint8)
    images = sorted((dest / "images").rglob("*.jpg"))
    assert len(images) == 4
    by_item = {}
    for r in rows:
        if r["mask"] is not None:
            by_item.setdefault(r["item_id"], {})[r["task"]] = r
    index = [json.loads(line) for line in (dest / "index.jsonl").read_text().splitlines()]
    for e in index:
        img = dest / e["image"]
        assert cv2.imread(str(img)).shape == (H, W, 3)  # the link resolves to the RGB
        label = Path(img2label_path(str(img)))
        assert label == dest / e["label"]
        got = parse_yolo_seg_labels(label, H, W)
        i = int(e["item_id"].split("/")[1][-1])
        split = "test" if i == 0 else "train"
        assert e["image"].startswith(f"images/{split}/")
        for task, mask in _shapes(i).items():
            back = got[{v: k for k, v in cfg["names"].items()}[task]]
            # within a pixel of polygon error: what differs lies on the mask's boundary
            assert (back <= cv2.dilate(mask.astype(np.uint8), kernel).astype(bool)).all()
            assert (cv2.erode(mask.astype(np.uint8), kernel).astype(bool) <= back).all()
            assert abs(int(back.sum()) - int(mask.sum())) <= 0.25 * mask.sum()


def test_cli_copy_images_and_refusals(tmp_path):
    out, _ = _run(tmp_path, n=2)
    res = CliRunner().invoke(
        app, ["export", "yolo-seg", str(out), "-o", str(tmp_path / "y"), "--copy-images", "--no-progress"]
    )
    assert res.exit_code == 0, res.output
    assert "wrote 2 images" in res.output
    imgs = list((tmp_path / "y" / "images").rglob("*.jpg"))
    assert imgs and not any(p.is_symlink() for p in imgs)
    res = CliRunner().invoke(app, ["export", "yolo-seg", str(out), "-o", str(out)])
    assert res.exit_code == 2 and res.output.startswith("error: ")


def test_image_names_never_hold_an_images_folder(tmp_path):
    from tools.export.yolo import image_name

    assert image_name("data/images/a:b") == "data__images__a_b"
    assert len(image_name("x/" + "y" * 300)) == 120
