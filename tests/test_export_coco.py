"""The COCO export: loads in pycocotools, and its masks decode to the records' masks."""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from pycocotools.coco import COCO
from test_audit_records import write_run
from typer.testing import CliRunner

from schemas.record import records_table
from schemas.rle import decode_mask, encode_mask
from tools.cli import app
from tools.export.coco import export_coco


def _load(path: Path) -> COCO:
    with contextlib.redirect_stdout(io.StringIO()):
        return COCO(str(path))


@pytest.mark.parametrize("mode", ["task", "part"])
def test_coco_masks_decode_to_the_records(tmp_path: Path, mode: str) -> None:
    out, rows = write_run(tmp_path)
    path = tmp_path / "coco.json"
    export_coco(out, path, mode)
    coco = _load(path)
    with_mask = [r for r in rows if r["mask"] is not None]
    assert len(coco.getAnnIds()) == len(with_mask) > 0
    names = {c["name"] for c in coco.loadCats(coco.getCatIds())}
    assert names == {r[mode] for r in with_mask}
    assert len(coco.getImgIds()) == len({r["item_id"] for r in with_mask})
    by_key = {(r["item_id"], r["task"]): r for r in with_mask}
    for ann in coco.loadAnns(coco.getAnnIds()):
        img = coco.loadImgs(ann["image_id"])[0]
        rec = by_key[(img["item_id"], ann["task"])]
        assert img["file_name"] == rec["rgb_path"] and (img["height"], img["width"]) == (120, 160)
        assert coco.loadCats(ann["category_id"])[0]["name"] == rec[mode]
        want = decode_mask(rec["mask"])
        got = coco.annToMask(ann).astype(bool)
        assert np.array_equal(got, want)
        ys, xs = np.nonzero(want)
        assert ann["bbox"] == [xs.min(), ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1]
        assert ann["area"] == int(want.sum()) and ann["iscrowd"] == 0
        x0, y0, x1, y1 = rec["object_box"]
        assert ann["object_bbox"] == pytest.approx([x0, y0, x1 - x0, y1 - y0])
    # Per-category lookups work (the index is built from category_id).
    cat = coco.getCatIds(catNms=[with_mask[0][mode]])
    assert len(coco.getAnnIds(catIds=cat)) == sum(r[mode] == with_mask[0][mode] for r in with_mask)
    info = json.loads(path.read_text(encoding="utf-8"))["info"]
    assert sum(info["records_without_mask"].values()) == len(rows) - len(with_mask)


def test_coco_rejects_a_mask_of_the_wrong_size(tmp_path: Path) -> None:
    out, rows = write_run(tmp_path)
    rec = next(r for r in rows if r["mask"] is not None)
    rec["mask"] = encode_mask(np.ones((10, 10), bool))
    for f in (out / "records").glob("*.parquet"):
        f.unlink()
    pq.write_table(records_table(rows), out / "records" / "shard-0.parquet")
    with pytest.raises(ValueError, match=rf"record \({rec['item_id']}, {rec['task']}\): mask is 10x10"):
        export_coco(out, tmp_path / "c.json")


def test_cli_export_coco(tmp_path: Path) -> None:
    out, rows = write_run(tmp_path)
    res = CliRunner().invoke(
        app, ["export", "coco", str(out), "-o", str(tmp_path / "c.json"), "--no-progress"]
    )
    assert res.exit_code == 0, res.output
    n = sum(r["mask"] is not None for r in rows)
    assert f"{n} instances" in res.output
    res = CliRunner().invoke(
        app, ["export", "coco", str(out), "-o", str(tmp_path / "c.json"), "-c", "object"]
    )
    assert res.exit_code == 2
    res = CliRunner().invoke(
        app, ["export", "coco", str(tmp_path / "missing"), "-o", str(tmp_path / "c.json")]
    )
    assert res.exit_code == 2 and "run directory not found" in res.output


def test_coco_file_names_relative_to_an_image_root(tmp_path: Path) -> None:
    out, rows = write_run(tmp_path)
    data = export_coco(out, tmp_path / "c.json", image_root=tmp_path)
    names = {img["file_name"] for img in data["images"]}
    assert names and all(n.startswith("images/mug_") and n.endswith("_rgb.png") for n in names)
    assert all((tmp_path / n).is_file() for n in names)
    with pytest.raises(ValueError, match="is not under --image-root"):
        export_coco(out, tmp_path / "c.json", image_root=tmp_path / "images" / "elsewhere")
