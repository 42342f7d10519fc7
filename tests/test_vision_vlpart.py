"""The vlpart backend's own logic, against a fake detectron2 + VLPart with the API VLPart's demo uses.

detectron2 is not installable here, so this checks only our side: the config we build, the vocabulary
we set per request (CLIP embeddings of "a mug handle" + a background column, on every cascade head), the
BGR image we hand over, and how instances become a part mask or detections. It cannot show that real
VLPart weights give good masks.
"""

from __future__ import annotations

import importlib.machinery
import sys
import types

import numpy as np
import pytest
import torch

from stages.detect.base import DetectRequest
from stages.segment.base import PartRequest


class _Node(types.SimpleNamespace):
    def __getattr__(self, name):  # cfg.MODEL.ROI_HEADS... created on first access, like a CfgNode
        value = _Node()
        setattr(self, name, value)
        return value


class _Cfg(_Node):
    def merge_from_file(self, path):
        self.merged = str(path)

    def freeze(self):
        self.frozen = True


class _Boxes:
    def __init__(self, t):
        self.tensor = t


class _Instances:
    def __init__(self, **fields):
        self._fields = fields
        for k, v in fields.items():
            setattr(self, k, v)

    def __len__(self):
        return len(self.scores)

    def has(self, name):
        return name in self._fields

    def to(self, device):
        return self


class _Head(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.cls_score = types.SimpleNamespace(zs_weight_inference=None)


class _Predictor:
    """One instance per vocabulary entry c: box [10c, 10c, 10c+20, 10c+20], score 0.9 - 0.1c."""

    seen: list = []

    def __init__(self, cfg):
        self.cfg = cfg
        self.model = types.SimpleNamespace(device=torch.device("cpu"),
                                           roi_heads=types.SimpleNamespace(box_predictor=torch.nn.ModuleList(
                                               [_Head(), _Head(), _Head()])))

    def __call__(self, image_bgr):
        heads = self.model.roi_heads.box_predictor
        weights = heads[0].cls_score.zs_weight_inference
        assert all(h.cls_score.zs_weight_inference is weights for h in heads)
        _Predictor.seen.append((image_bgr.copy(), weights.clone()))
        n = weights.shape[1] - 1  # the last column is background
        h, w = image_bgr.shape[:2]
        masks = torch.zeros((n, h, w), dtype=torch.bool)
        boxes = []
        for c in range(n):
            masks[c, 10 * c : 10 * c + 20, 10 * c : 10 * c + 20] = True
            boxes.append([10 * c, 10 * c, 10 * c + 20, 10 * c + 20])
        return {"instances": _Instances(pred_masks=masks, scores=torch.tensor([0.9 - 0.1 * c for c in range(n)]),
                                        pred_boxes=_Boxes(torch.tensor(boxes, dtype=torch.float32).reshape(-1, 4)),
                                        pred_classes=torch.arange(n))}


class _TextEncoder(torch.nn.Module):
    texts: list = []

    def forward(self, texts):
        _TextEncoder.texts.extend(texts)
        return torch.stack([torch.full((8,), float(len(t))) for t in texts])  # (N, D)


def _module(name, **attrs):
    mod = types.ModuleType(name)
    mod.__spec__ = importlib.machinery.ModuleSpec(name, None)
    for k, v in attrs.items():
        setattr(mod, k, v)
    return mod


@pytest.fixture
def fake_vlpart(monkeypatch, tmp_path):
    mods = {
        "detectron2": _module("detectron2"),
        "detectron2.config": _module("detectron2.config", get_cfg=_Cfg),
        "detectron2.engine": _module("detectron2.engine"),
        "detectron2.engine.defaults": _module("detectron2.engine.defaults", DefaultPredictor=_Predictor),
        "vlpart": _module("vlpart"),
        "vlpart.config": _module("vlpart.config", add_vlpart_config=lambda cfg: setattr(cfg, "vlpart", True)),
        "vlpart.modeling": _module("vlpart.modeling"),
        "vlpart.modeling.text_encoder": _module("vlpart.modeling.text_encoder"),
        "vlpart.modeling.text_encoder.text_encoder": _module(
            "vlpart.modeling.text_encoder.text_encoder", build_text_encoder=lambda pretrain: _TextEncoder()),
    }
    for name, mod in mods.items():
        monkeypatch.setitem(sys.modules, name, mod)
    _Predictor.seen.clear()
    _TextEncoder.texts.clear()
    cfg, weights = tmp_path / "vlpart.yaml", tmp_path / "vlpart.pth"
    cfg.write_text("MODEL: {}\n")
    weights.write_bytes(b"")
    return f"vlpart:{cfg},{weights}"


def test_vlpart_segmenter_sets_the_part_vocabulary_and_picks_the_mask_in_the_box(fake_vlpart):
    from stages.segment.vlpart import VLPartSegmenter

    seg = VLPartSegmenter(fake_vlpart.split(":", 1)[1], threshold=0.4, device="cpu")
    img = np.zeros((60, 80, 3), np.uint8)
    img[..., 0] = 200  # red in RGB
    out = seg.segment([PartRequest(img, "mug", "handle", (0, 0, 40, 40), "grasp", {})])
    assert _TextEncoder.texts == ["a mug handle"]
    bgr, weights = _Predictor.seen[0]
    assert bgr[0, 0, 2] == 200 and bgr[0, 0, 0] == 0  # handed over as BGR
    assert weights.shape == (8, 2) and torch.all(weights[:, 1] == 0)  # one class + background
    np.testing.assert_allclose(weights[:, 0].norm().item(), 1.0, rtol=1e-6)  # L2-normalised per class
    assert out[0] is not None and out[0].mask[:20, :20].all() and out[0].mask.sum() == 400
    assert out[0].score == pytest.approx(0.9)
    cfg = seg._predictor.cfg
    assert cfg.vlpart and cfg.frozen and cfg.MODEL.ROI_HEADS.SCORE_THRESH_TEST == 0.4
    assert cfg.MODEL.DEVICE == "cpu" and cfg.MODEL.WEIGHTS.endswith("vlpart.pth")
    # an object box that holds none of the instance masks: no mask
    assert seg.segment([PartRequest(img, "mug", "rim", (50, 50, 80, 60), "contain", {})]) == [None]
    assert seg.info()["checkpoint"].endswith("vlpart.pth")


def test_vlpart_detector_labels_instances_with_the_item_names(fake_vlpart):
    import stages.segment.vlpart  # noqa: F401 - registers the detector (not lazily known to DETECTORS yet)
    from stages.detect.base import DETECTORS

    det = DETECTORS.create(fake_vlpart, threshold=0.75)
    img = np.zeros((40, 50, 3), np.uint8)
    out = det.detect([DetectRequest(img, ["mug", "knife", "spoon"], {}), DetectRequest(img, [], {})])
    assert _TextEncoder.texts == ["a mug", "a knife", "a spoon"]
    # scores 0.9, 0.8, 0.7: the threshold drops spoon
    assert out[0].labels == ["mug", "knife"]
    np.testing.assert_allclose(out[0].boxes, [[0, 0, 20, 20], [10, 10, 30, 30]])
    assert len(out[1]) == 0


def test_vlpart_whole_object_request_uses_the_objects_name(fake_vlpart):
    from stages.segment.vlpart import VLPartSegmenter

    seg = VLPartSegmenter(fake_vlpart.split(":", 1)[1], threshold=0.4, device="cpu")
    img = np.zeros((60, 80, 3), np.uint8)
    out = seg.segment([PartRequest(img, "mug", "", (0, 0, 40, 40), "grasp", {})])
    assert _TextEncoder.texts == ["a mug"]  # the object's own name, not "a mug "
    assert out[0] is not None and out[0].mask.sum() == 400
