"""Open-vocabulary detectors (owlv2, grounding-dino) with tiny random models loaded through their specs."""

from __future__ import annotations

import numpy as np
import pytest

from stages.detect.base import DETECTORS, Detections, DetectRequest
from stages.detect.grounding_dino import caption, gdino_boxes, token_spans
from stages.detect.owlv2 import owlv2_boxes
from storage.errors import SpecError
from tests.helpers.tiny_models import zoo


@pytest.fixture(scope="module")
def models():
    z = zoo()
    return {"owlv2": z["owlv2"], "owlv2-blind": z["owlv2-blind"], "gdino": z["grounding-dino"],
            "gdino-flat": z["grounding-dino-flat"]}


def _image(h: int, w: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def _inside(dets: Detections, h: int, w: int) -> bool:
    b = dets.boxes
    return bool(((b[:, 0] >= 0) & (b[:, 1] >= 0) & (b[:, 2] <= w) & (b[:, 3] <= h)).all())


# -- OWLv2 ----------------------------------------------------------------------------------------------


def test_owlv2_boxes_map_the_padded_square_back_to_the_image():
    # 80 wide x 40 high: OWLv2 padded it to 80 x 80 (bottom), so fractions scale by 80 in both axes.
    boxes = np.array(
        [
            [0.25, 0.25, 0.5, 0.5],  # -> [0, 0, 40, 40]
            [0.75, 0.40, 0.5, 0.4],  # -> [40, 16, 80, 48] -> y clipped to 40
            [0.50, 0.90, 0.2, 0.1],  # wholly in the padding -> dropped
        ]
    )
    logits = np.array([[3.0, -3.0, 9.0], [-3.0, 2.0, 9.0], [5.0, 5.0, 9.0]])  # 3rd query is batch padding
    dets = owlv2_boxes(logits, boxes, ["mug", "knife"], height=40, width=80, threshold=0.5)
    assert dets.labels == ["mug", "knife"]
    np.testing.assert_allclose(dets.boxes, [[0, 0, 40, 40], [40, 16, 80, 40]], atol=1e-4)
    np.testing.assert_allclose(dets.scores, 1 / (1 + np.exp([-3.0, -2.0])), rtol=1e-6)
    assert len(owlv2_boxes(logits, boxes, ["mug", "knife"], 40, 80, threshold=0.99)) == 0


def test_owlv2_on_a_non_square_image_matches_transformers_post_processing(models):
    import torch
    from transformers import Owlv2ForObjectDetection, Owlv2Processor

    spec = f"owlv2:{models['owlv2']}"
    det = DETECTORS.create(spec, threshold=0.0, nms_iou=1.0, max_detections=10_000, fast_preprocess=False)
    h, w = 90, 40
    img = _image(h, w)
    ours = det.detect([DetectRequest(img, ["mug", "knife"], {})])[0]
    assert len(ours) > 0 and _inside(ours, h, w)

    proc = Owlv2Processor.from_pretrained(models["owlv2"])
    model = Owlv2ForObjectDetection.from_pretrained(models["owlv2"]).eval()
    texts = ["a photo of a mug", "a photo of a knife"]
    with torch.no_grad():
        out = model(**proc(text=[texts], images=[img], return_tensors="pt"))
    ref = proc.post_process_grounded_object_detection(out, threshold=-1.0, target_sizes=[(max(h, w), max(h, w))])[0]
    ref_d = Detections(ref["boxes"].numpy(), ref["scores"].numpy(), [["mug", "knife"][i] for i in ref["labels"]])
    ref_d = ref_d.clip(h, w)
    area = (ref_d.boxes[:, 2] - ref_d.boxes[:, 0]) * (ref_d.boxes[:, 3] - ref_d.boxes[:, 1])
    ref_d = ref_d.select(np.flatnonzero(area > 0))
    order_ours = np.lexsort((ours.boxes[:, 0], -ours.scores))
    order_ref = np.lexsort((ref_d.boxes[:, 0], -ref_d.scores))
    np.testing.assert_allclose(ours.boxes[order_ours], ref_d.boxes[order_ref], atol=1e-3)
    np.testing.assert_allclose(ours.scores[order_ours], ref_d.scores[order_ref], atol=1e-5)
    assert [ours.labels[i] for i in order_ours] == [ref_d.labels[i] for i in order_ref]


@pytest.mark.parametrize("shape", [(120, 160), (90, 40), (64, 64)])
def test_owlv2_fast_preprocessing_matches_the_transformers_processor(shape):
    import cv2
    from transformers import Owlv2ImageProcessorPil

    from stages.detect.owlv2 import owlv2_pixels

    img = cv2.GaussianBlur(_image(*shape), (5, 5), 1.5)  # photo-like, not pure noise
    for side in (96, 200):  # shrink (anti-aliased) and enlarge
        proc = Owlv2ImageProcessorPil(size={"height": side, "width": side})
        ref = proc(images=[img], return_tensors="np")["pixel_values"][0]
        ours = owlv2_pixels(img, side, proc.image_mean, proc.image_std)
        assert ours.shape == ref.shape == (3, side, side) and ours.dtype == np.float32
        diff = np.abs(ours - ref)
        assert diff[:, 2:-2, 2:-2].max() < 0.05  # interior (scipy mirrors at the border, OpenCV reflects)
        assert diff.max() < 0.15 and diff.mean() < 2e-3  # border: < 0.04 in [0, 1] intensity


def test_owlv2_detector_uses_the_fast_path_and_agrees_with_transformers_path(models):
    spec = f"owlv2:{models['owlv2']}"
    fast = DETECTORS.create(spec, threshold=0.0, nms_iou=1.0, max_detections=10_000)
    slow = DETECTORS.create(spec, threshold=0.0, nms_iou=1.0, max_detections=10_000, fast_preprocess=False)
    fast.setup()
    slow.setup()
    assert fast._side == 32 and slow._side is None
    assert fast.info()["fast_preprocess"] is True
    import cv2

    req = [DetectRequest(cv2.GaussianBlur(_image(60, 100), (5, 5), 1.5), ["mug", "knife"], {})]
    a, b = fast.detect(req)[0], slow.detect(req)[0]
    assert len(a) == len(b) > 0
    np.testing.assert_allclose(np.sort(a.scores), np.sort(b.scores), atol=0.02)


def test_owlv2_batches_mixed_name_lists_and_records_its_checkpoint(models):
    det = DETECTORS.create(f"owlv2:{models['owlv2']}", threshold=0.0, batch_size=2)
    assert det.resources.num_gpus == 0 and det.resources.batch_size == 2
    reqs = [
        DetectRequest(_image(48, 64, 1), ["mug", "knife", "spoon"], {}),
        DetectRequest(_image(30, 70, 2), ["hammer"], {}),
        DetectRequest(_image(64, 32, 3), ["cup", "bowl"], {}),
    ]
    out = det.detect(reqs)
    assert len(out) == 3
    for req, dets in zip(reqs, out, strict=True):
        assert len(dets) > 0
        assert set(dets.labels) <= set(req.names)
        assert _inside(dets, *req.image.shape[:2])
        assert np.all(np.diff(dets.scores) <= 0)  # sorted by score
    info = det.info()
    assert info["checkpoint"] == str(models["owlv2"].resolve())
    assert info["threshold"] == 0.0 and info["device"] == "cpu" and info["dtype"] == "float32"


def test_owlv2_empty_results(models):
    blind = DETECTORS.create(f"owlv2:{models['owlv2-blind']}")
    assert blind.threshold == 0.5  # the paper's default
    out = blind.detect([DetectRequest(_image(40, 60), ["mug"], {}), DetectRequest(_image(40, 60), [], {})])
    assert [len(d) for d in out] == [0, 0]
    assert out[0].boxes.shape == (0, 4)


def test_owlv2_per_label_nms_removes_duplicates(models):
    det_all = DETECTORS.create(f"owlv2:{models['owlv2']}", threshold=0.0, nms_iou=1.0, max_detections=10_000)
    det_nms = DETECTORS.create(f"owlv2:{models['owlv2']}", threshold=0.0, nms_iou=0.3)
    img = _image(64, 64)
    a = det_all.detect([DetectRequest(img, ["mug"], {})])[0]
    b = det_nms.detect([DetectRequest(img, ["mug"], {})])[0]
    assert len(b) < len(a)
    from stages.detect.base import box_iou

    iou = box_iou(b.boxes, b.boxes)
    np.fill_diagonal(iou, 0)
    assert iou.max() <= 0.3 + 1e-6


# -- Grounding DINO -------------------------------------------------------------------------------------


def test_grounding_dino_caption_and_token_spans(models):
    from transformers import AutoTokenizer

    text, spans = caption(["a mug", "a wine glass"])
    assert text == "a mug. a wine glass."
    assert [text[s:e] for s, e in spans] == ["a mug", "a wine glass"]
    tok = AutoTokenizer.from_pretrained(models["gdino"])
    enc = tok(text, return_offsets_mapping=True)
    spans_t = token_spans(enc["offset_mapping"], spans)
    ids = enc["input_ids"]
    assert all(ids[t] not in (101, 102, 1012) for s in spans_t for t in s)  # no [CLS] [SEP] '.'
    assert tok.decode([ids[t] for t in spans_t[0]]).replace(" ", "") == "amug"
    assert tok.decode([ids[t] for t in spans_t[1]]).replace(" ", "") == "awineglass"


def test_grounding_dino_boxes_scale_by_width_and_height():
    tokens = [[1, 2], [4, 5]]
    logits = np.full((2, 8), -10.0)
    logits[0, 2] = 3.0  # query 0 -> name 0
    logits[1, 5] = 1.0  # query 1 -> name 1
    boxes = np.array([[0.5, 0.5, 0.5, 0.5], [0.1, 0.9, 0.4, 0.4]])
    dets = gdino_boxes(logits, boxes, ["mug", "knife"], tokens, height=40, width=100, threshold=0.5)
    assert dets.labels == ["mug", "knife"]
    np.testing.assert_allclose(dets.boxes, [[25, 10, 75, 30], [0, 28, 30, 40]], atol=1e-4)
    assert len(gdino_boxes(logits, boxes, ["mug", "knife"], [[], []], 40, 100, 0.5)) == 0


def test_grounding_dino_detects_on_a_non_square_image(models):
    det = DETECTORS.create(f"grounding-dino:{models['gdino']}", threshold=0.0)
    h, w = 50, 120
    out = det.detect([DetectRequest(_image(h, w), ["mug", "knife"], {}), DetectRequest(_image(80, 30), [], {})])
    assert len(out[0]) > 0 and _inside(out[0], h, w)
    assert set(out[0].labels) <= {"mug", "knife"}
    assert len(out[1]) == 0
    assert det.info()["checkpoint"] == str(models["gdino"].resolve())


def test_grounding_dino_threshold_and_empty_result(models):
    # The flat model scores every query exactly 0.5.
    spec = f"grounding-dino:{models['gdino-flat']}"
    img = _image(60, 90)
    kept = DETECTORS.create(spec, threshold=0.5).detect([DetectRequest(img, ["mug"], {})])[0]
    assert len(kept) > 0 and np.allclose(kept.scores, 0.5)
    none = DETECTORS.create(spec, threshold=0.6).detect([DetectRequest(img, ["mug"], {})])[0]
    assert len(none) == 0


def test_grounding_dino_splits_long_name_lists_into_captions(models):
    det = DETECTORS.create(f"grounding-dino:{models['gdino-flat']}", threshold=0.5, nms_iou=1.0,
                           max_detections=1000)
    det.setup()
    names = ["mug", "knife", "spoon", "hammer", "turner", "scissors", "trowel", "tenderizer"]
    groups = det.captions(names)
    assert len(groups) > 1 and [n for g in groups for n in g] == names
    for g in groups:
        text, _ = caption([det.phrase(n) for n in g])
        assert len(det.processor.tokenizer(text)["input_ids"]) <= det.max_text_len
    dets = det.detect([DetectRequest(_image(64, 64), names, {})])[0]
    # Every caption pass ran: with all scores tied, each pass contributes its first name's boxes.
    assert {g[0] for g in groups} <= set(dets.labels)


# -- options --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("backend", ["owlv2", "grounding-dino"])
def test_detector_option_errors(models, backend, tmp_path):
    path = models["owlv2" if backend == "owlv2" else "gdino"]
    with pytest.raises(SpecError, match=r"\[detector\] unknown key 'colour'"):
        DETECTORS.create(f"{backend}:{path}", colour="red")
    with pytest.raises(SpecError, match=r"threshold = 1.5"):
        DETECTORS.create(f"{backend}:{path}", threshold=1.5)
    with pytest.raises(SpecError, match=r"threshold = 'high'"):
        DETECTORS.create(f"{backend}:{path}", threshold="high")
    with pytest.raises(SpecError, match="text_template"):
        DETECTORS.create(f"{backend}:{path}", text_template="no placeholder")
    with pytest.raises(SpecError, match="device"):
        DETECTORS.create(f"{backend}:{path}", device="tpu")
    with pytest.raises(SpecError, match="not found"):
        DETECTORS.create(f"{backend}:{tmp_path / 'missing'}")
    (tmp_path / "empty").mkdir()
    with pytest.raises(SpecError, match="config.json"):
        DETECTORS.create(f"{backend}:{tmp_path / 'empty'}")


def test_detector_defaults_and_cuda_request_without_gpu(models):
    import torch

    det = DETECTORS.create("owlv2")  # no argument: the default hub id, nothing loaded yet
    assert det.spec == "owlv2:google/owlv2-base-patch16-ensemble"
    if not torch.cuda.is_available():
        cuda = DETECTORS.create(f"owlv2:{models['owlv2']}", device="cuda")
        assert cuda.resources.num_gpus == 1.0
        with pytest.raises(SpecError, match="no CUDA device"):
            cuda.setup()
