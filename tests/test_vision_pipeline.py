"""The full pipeline through local Ray with tiny transformers backends on synthesized UMD data.

Random weights make the answers meaningless; what is checked is that every (item, task) gets one valid
record, statuses are documented ones, masks and boxes are in the image's frame, and backend_info names
the checkpoints the records came from.
"""

from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq
import pytest

from manifests.io import read_manifest
from pipeline.config import load_config
from pipeline.run import label
from schemas.record import RECORD_SCHEMA
from schemas.rle import decode_mask
from schemas.status import Status
from storage.run_folder import read_records
from tests.helpers.tiny_models import zoo
from tests.helpers.umd_data import make_umd

FINAL = {s.value for s in Status} - {Status.PENDING.value}


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    return make_umd(tmp_path_factory.mktemp("umd-vision"), scenes=3, seed=11)


@pytest.fixture(scope="module")
def tiny():
    z = zoo()
    return {
        "owlv2": z["owlv2-eager"],  # every patch detected
        "sam": z["sam"],
        "gdino": z["grounding-dino"],
        "clipseg": z["clipseg-all"],  # mask = the object box
    }


def _config(detector: str, segmenter: str, **segmenter_options):
    return load_config(None, {
        "detector": {"backend": detector, "threshold": 0.5},
        "segmenter": {"backend": segmenter, **segmenter_options},
        "grounding": {"backend": "table:builtin"},
        "grasp": {"backend": "none"},
        "run": {"batch_size": 4, "progress": False, "workers": 1},
    })


def _check_records(out, manifest) -> list[dict]:
    items = read_manifest(manifest)
    expected = {(i, t) for i, ts in zip(items["item_id"].to_pylist(), items["tasks"].to_pylist(), strict=True)
                for t in ts}
    for shard in (out / "records").glob("*.parquet"):
        assert pq.read_schema(shard).equals(RECORD_SCHEMA, check_metadata=False)
    recs = read_records(out).to_pylist()
    assert {(r["item_id"], r["task"]) for r in recs} == expected and len(recs) == len(expected)
    for r in recs:
        assert r["status"] in FINAL, r["status"]
        h, w = r["image_height"], r["image_width"]
        for d in r["detections"]:
            x0, y0, x1, y1 = d["box"]
            assert 0 <= x0 < x1 <= w and 0 <= y0 < y1 <= h
            assert d["label"] in r["objects"]
        if r["mask"] is not None:
            mask = decode_mask(r["mask"])
            assert mask.shape == (h, w) and mask.any()
            x0, y0, x1, y1 = r["object_box"]
            ys, xs = np.nonzero(mask)
            assert xs.min() >= np.floor(x0) and xs.max() < np.ceil(x1)
            assert ys.min() >= np.floor(y0) and ys.max() < np.ceil(y1)
    return recs


def test_owlv2_and_sam_through_ray(corpus, tiny, ray_local, tmp_path):
    _, manifest = corpus
    out = tmp_path / "out"
    label(manifest, out, _config(f"owlv2:{tiny['owlv2']}", f"sam:{tiny['sam']}"))
    recs = _check_records(out, manifest)
    assert any(r["detections"] for r in recs)  # the eager detector found the objects
    for r in recs:
        info = json.loads(r["backend_info"])
        assert info["detector"]["checkpoint"] == str(tiny["owlv2"].resolve())
        assert info["detector"]["threshold"] == 0.5
        seg = info["segmenter"]
        assert seg["checkpoint"] == str(tiny["sam"].resolve())
        assert seg["part_detector"]["checkpoint"] == str(tiny["owlv2"].resolve())
        assert r["backends"]["detector"] == f"owlv2:{tiny['owlv2']}"
        if r["status"] == Status.OK.value:
            assert r["part"] == r["parts_tried"][-1] and 0.0 <= r["mask_score"] <= 1.0
    assert any(r["status"] == Status.OK.value for r in recs)  # some part box gave a SAM mask


def test_grounding_dino_and_clipseg_through_ray(corpus, tiny, ray_local, tmp_path):
    _, manifest = corpus
    out = tmp_path / "out"
    label(manifest, out, _config(f"grounding-dino:{tiny['gdino']}", f"clipseg:{tiny['clipseg']}",
                                 mask_threshold=0.5))
    recs = _check_records(out, manifest)
    for r in recs:
        info = json.loads(r["backend_info"])
        assert info["detector"]["checkpoint"] == str(tiny["gdino"].resolve())
        assert info["segmenter"]["checkpoint"] == str(tiny["clipseg"].resolve())
        if r["object_box"] is not None and r["status"] == Status.OK.value:
            # the all-foreground CLIPSeg gives exactly the (rounded-out) object box
            x0, y0, x1, y1 = r["object_box"]
            expect = np.zeros((r["image_height"], r["image_width"]), bool)
            expect[int(np.floor(y0)):int(np.ceil(y1)), int(np.floor(x0)):int(np.ceil(x1))] = True
            np.testing.assert_array_equal(decode_mask(r["mask"]), expect)
    # a detected object always gets its (all-foreground) mask: nothing ends in no_part
    assert all(r["status"] == Status.OK.value for r in recs if r["object_box"] is not None)
    assert any(r["status"] == Status.OK.value for r in recs)
