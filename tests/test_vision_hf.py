"""The shared plumbing of the transformers backends (stages/hf.py) and their half-precision path."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest

from stages.context import RunContext
from stages.detect.base import DETECTORS, DetectRequest
from stages.hf import (
    check_options,
    checkpoint_info,
    choose_dtype,
    crop_window,
    name_text,
    resolve_checkpoint,
)
from stages.segment.base import SEGMENTERS, PartRequest
from storage.errors import SpecError
from tests.helpers.tiny_models import zoo


def test_check_options_types_and_unknown_keys():
    defaults = {"threshold": 0.5, "batch_size": 4, "crop": True, "template": "a {}", "extra": None}
    out = check_options("detector", "x", {"threshold": 1, "extra": [1]}, defaults)
    assert out["threshold"] == 1.0 and isinstance(out["threshold"], float) and out["extra"] == [1]
    with pytest.raises(SpecError, match=r"\[detector\] unknown key 'nope' for the x backend; known: batch_size"):
        check_options("detector", "x", {"nope": 1}, defaults)
    for key, bad in [("batch_size", 2.5), ("batch_size", True), ("crop", 1), ("template", 3), ("threshold", "1")]:
        with pytest.raises(SpecError, match=rf"\[detector\] {key} = "):
            check_options("detector", "x", {key: bad}, defaults)
    with pytest.raises(SpecError, match="unknown key 'run_detector'"):  # options are the user's only
        check_options("detector", "x", {"run_detector": "gt"}, defaults)


def test_dtype_choice():
    assert choose_dtype("auto", "cuda") == "float16" and choose_dtype("auto", "cuda:1") == "float16"
    assert choose_dtype("auto", "cpu") == "float32"
    assert choose_dtype("bf16", "cpu") == "bfloat16" and choose_dtype("fp32", "cuda") == "float32"


def test_checkpoints_local_hub_and_revision(tmp_path):
    hub = resolve_checkpoint("detector", "owlv2", "google/owlv2-base-patch16", None)
    assert hub.local is None and hub.source == "google/owlv2-base-patch16"
    model = SimpleNamespace(config=SimpleNamespace(_commit_hash="a" * 40))
    assert checkpoint_info(hub, model, None) == {"checkpoint": "google/owlv2-base-patch16", "revision": "a" * 40}
    assert checkpoint_info(hub, SimpleNamespace(), "v1")["revision"] == "v1"
    snap = tmp_path / "models--x--y" / "snapshots" / ("0123456789abcdef" * 3)[:40]
    snap.mkdir(parents=True)
    (snap / "config.json").write_text("{}")
    local = resolve_checkpoint("detector", "owlv2", str(snap), None)
    assert local.local == snap.resolve()
    assert checkpoint_info(local, model, None) == {"checkpoint": str(snap.resolve()), "revision": snap.name}
    default = resolve_checkpoint("segmenter", "sam", "", "facebook/sam-vit-base")
    assert default.source == "facebook/sam-vit-base"
    with pytest.raises(SpecError, match="needs a checkpoint"):
        resolve_checkpoint("segmenter", "sam", " ", None)
    with pytest.raises(SpecError, match="not found"):
        resolve_checkpoint("segmenter", "sam", "./nowhere", None)


def test_crop_window_and_names():
    assert crop_window((10, 20, 30, 60), 0.1, 100, 100) == (8, 16, 32, 64)
    assert crop_window((0, 0, 100, 50), 0.5, 50, 100) == (0, 0, 100, 50)  # clipped to the image
    assert crop_window((40, 40, 40, 40), 0.0, 100, 100) == (40, 40, 41, 41)  # never empty
    assert name_text("mug:handle") == "mug handle" and name_text(" wine_glass ") == "wine glass"


@pytest.fixture(scope="module")
def tiny():
    z = zoo()
    return {"owlv2": z["owlv2-eager"], "gdino": z["grounding-dino"], "sam": z["sam"], "clipseg": z["clipseg-all"]}


@pytest.mark.parametrize("dtype", ["float16", "bfloat16"])
def test_half_precision_path_runs_every_backend(tiny, dtype):
    """What runs on a GPU (fp16 by default there) runs here too, on the CPU: same shapes, same frames."""
    owl = tiny["owlv2"]
    img = np.random.default_rng(0).integers(0, 256, (48, 80, 3), dtype=np.uint8)
    for spec in (f"owlv2:{owl}", f"grounding-dino:{tiny['gdino']}"):
        det = DETECTORS.create(spec, dtype=dtype, threshold=0.0)
        dets = det.detect([DetectRequest(img, ["mug"], {})])[0]
        assert len(dets) > 0 and dets.boxes.dtype == np.float32
        assert (dets.boxes[:, 2] <= 80).all() and (dets.boxes[:, 3] <= 48).all()
        assert det.info()["dtype"] == dtype
    req = PartRequest(img, "mug", "handle", (5, 5, 60, 40), "grasp", {})
    context = RunContext(f"owlv2:{owl}", make_detector=DETECTORS.create)
    for spec, opts in ((f"sam:{tiny['sam']}", {"context": context, "mask_threshold": -1e9}),
                       (f"clipseg:{tiny['clipseg']}", {})):
        seg = SEGMENTERS.create(spec, dtype=dtype, **opts)
        res = seg.segment([req])[0]
        assert res is not None and res.mask.shape == (48, 80) and res.mask[5:40, 5:60].all()
        assert not res.mask[:, 60:].any()
        assert json.loads(json.dumps(seg.info()))["dtype"] == dtype
