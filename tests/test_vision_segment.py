"""Part segmenters (sam, clipseg; sam3 and vlpart errors) with tiny random models loaded through their specs."""

from __future__ import annotations

import numpy as np
import pytest

from stages.context import RunContext
from stages.detect.base import DETECTORS
from stages.segment.base import SEGMENTERS, PartMask, PartRequest
from stages.segment.clipseg import heatmap_to_mask
from stages.segment.sam import best_part_box
from storage.errors import SpecError
from tests.helpers.tiny_models import zoo


def run_ctx(detector: str = "", **detector_options) -> RunContext:
    """The context the pipeline passes: the run's [detector] spec and options, and a detector factory."""
    return RunContext(detector=detector, detector_options=detector_options, make_detector=DETECTORS.create)


@pytest.fixture(scope="module")
def models():
    return zoo()


def _image(h: int, w: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def _req(img, box, part="handle", obj="mug", path="/data/a.jpg") -> PartRequest:
    return PartRequest(img, obj, part, box, "grasp", {"rgb_path": path})


def _box_mask(shape, box) -> np.ndarray:
    m = np.zeros(shape, bool)
    x0, y0, x1, y1 = int(np.floor(box[0])), int(np.floor(box[1])), int(np.ceil(box[2])), int(np.ceil(box[3]))
    m[y0:y1, x0:x1] = True
    return m


# -- SAM ------------------------------------------------------------------------------------------------


def test_best_part_box_shifts_from_the_crop_and_clips_to_the_object():
    boxes = np.array([[0, 0, 10, 10], [5, 5, 30, 30], [100, 100, 120, 120]], float)
    scores = np.array([0.6, 0.9, 0.99])
    box, score = best_part_box(boxes, scores, offset=(20, 10), object_box=(22, 12, 40, 30))
    # the 0.99 box falls outside the object; the 0.9 box [25, 15, 50, 40] clips to [25, 15, 40, 30]
    np.testing.assert_allclose(box, [25, 15, 40, 30])
    assert score == pytest.approx(0.9)
    assert best_part_box(boxes[2:], scores[2:], (20, 10), (22, 12, 40, 30)) is None


def test_sam_masks_are_full_size_and_clipped_to_the_object(models):
    seg = SEGMENTERS.create(f"sam:{models['sam']}", context=run_ctx(f"owlv2:{models['owlv2-eager']}"),
                            mask_threshold=-1e9)  # every pixel of SAM's mask is on: the clip decides
    h, w = 48, 90
    img = _image(h, w)
    box = (10.5, 4.0, 61.2, 40.0)
    out = seg.segment([_req(img, box), _req(img, (0, 0, 20, 20), part="rim")])
    for res, b in zip(out, [box, (0, 0, 20, 20)], strict=True):
        assert isinstance(res, PartMask)
        assert res.mask.shape == (h, w) and res.mask.dtype == bool
        assert not (res.mask & ~_box_mask((h, w), b)).any()  # nothing outside the object box
        assert res.mask.any() and 0.0 <= res.score <= 1.0
    info = seg.info()
    assert info["checkpoint"] == str(models["sam"].resolve())
    assert info["part_detector"]["checkpoint"] == str(models["owlv2-eager"].resolve())


def test_sam_box_prompt_matches_transformers_own_pipeline(models):
    """Our cached-embedding path and box scaling give the same mask as SamProcessor + SamModel directly."""
    import torch
    from transformers import SamModel, SamProcessor

    seg = SEGMENTERS.create(f"sam:{models['sam']}", context=run_ctx(f"owlv2:{models['owlv2-eager']}"))
    h, w = 60, 100
    img = _image(h, w, 3)
    box = (0.0, 0.0, float(w), float(h))  # the whole image: the clip to the object box is a no-op
    req = _req(img, box)
    part_box, _ = seg.part_boxes([req])[0]
    ours = seg.segment([req])[0]

    proc = SamProcessor.from_pretrained(models["sam"])
    model = SamModel.from_pretrained(models["sam"]).eval()
    inputs = proc(images=[img], input_boxes=[[list(map(float, part_box))]], return_tensors="pt")
    with torch.no_grad():
        out = model(pixel_values=inputs["pixel_values"], input_boxes=inputs["input_boxes"], multimask_output=False)
    ref = proc.image_processor.post_process_masks(out.pred_masks, inputs["original_sizes"],
                                                  inputs["reshaped_input_sizes"])[0][0, 0].numpy()
    if not ref.any():
        assert ours is None
    else:
        assert ours is not None
        np.testing.assert_array_equal(ours.mask, ref)


def test_sam_no_part_box_or_empty_mask_is_no_mask(models):
    img = _image(40, 64)
    blind = SEGMENTERS.create(f"sam:{models['sam']}", context=run_ctx(f"owlv2:{models['owlv2-blind']}"))
    assert blind.segment([_req(img, (5, 5, 50, 35))]) == [None]
    empty = SEGMENTERS.create(f"sam:{models['sam']}", part_detector=f"owlv2:{models['owlv2-eager']}",
                              context=run_ctx("gt"), mask_threshold=1e9)
    assert empty.segment([_req(img, (5, 5, 50, 35))]) == [None]


def test_sam_reuses_image_embeddings_across_rounds(models):
    seg = SEGMENTERS.create(f"sam:{models['sam']}", context=run_ctx(f"owlv2:{models['owlv2-eager']}"))
    seg.setup()
    calls = []
    real = seg.model.get_image_embeddings
    seg.model.get_image_embeddings = lambda pix, **kw: calls.append(len(pix)) or real(pix, **kw)
    img_a, img_b = _image(40, 64, 1), _image(40, 64, 2)
    seg.segment([_req(img_a, (5, 5, 50, 35), path="/a.jpg"), _req(img_a, (5, 5, 50, 35), "body", path="/a.jpg"),
                 _req(img_b, (0, 0, 30, 30), path="/b.jpg")])
    assert calls == [2]  # two distinct images, one pass
    seg.segment([_req(img_a, (5, 5, 50, 35), "rim", path="/a.jpg")])  # a re-prompt round on image a
    assert calls == [2]


def test_sam_part_detector_errors(models):
    with pytest.raises(SpecError, match="part detector"):
        SEGMENTERS.create(f"sam:{models['sam']}")
    with pytest.raises(SpecError, match="cannot be 'gt'"):
        SEGMENTERS.create(f"sam:{models['sam']}", context=run_ctx("gt"))
    with pytest.raises(SpecError, match="checkpoint directory not found"):
        SEGMENTERS.create(f"sam:{models['sam']}", part_detector="owlv2:/nowhere/owlv2", context=run_ctx())
    with pytest.raises(SpecError, match="expected a detector spec"):
        SEGMENTERS.create(f"sam:{models['sam']}", part_detector=3, context=run_ctx())


def test_sam_option_errors(models):
    base = {"context": run_ctx(f"owlv2:{models['owlv2']}")}
    with pytest.raises(SpecError, match=r"\[segmenter\] unknown key 'wat'"):
        SEGMENTERS.create(f"sam:{models['sam']}", wat=1, **base)
    with pytest.raises(SpecError, match="part_threshold"):
        SEGMENTERS.create(f"sam:{models['sam']}", part_threshold=2.0, **base)
    with pytest.raises(SpecError, match="batch_size"):
        SEGMENTERS.create(f"sam:{models['sam']}", batch_size=0, **base)


# -- CLIPSeg --------------------------------------------------------------------------------------------


def test_heatmap_to_mask_pastes_the_crop_back():
    probs = np.zeros((4, 4), np.float32)
    probs[:, 2:] = 1.0  # right half of the crop
    mask, score = heatmap_to_mask(probs, window=(10, 20, 30, 40), shape=(50, 60), object_box=(10, 20, 30, 40),
                                  threshold=0.5)
    assert mask.shape == (50, 60)
    ys, xs = np.nonzero(mask)
    assert xs.min() >= 19 and xs.max() == 29 and ys.min() == 20 and ys.max() == 39
    assert score > 0.5


def test_clipseg_all_foreground_gives_exactly_the_object_box(models):
    seg = SEGMENTERS.create(f"clipseg:{models['clipseg-all']}", context=run_ctx("gt"))
    h, w = 50, 100
    img = _image(h, w)
    boxes = [(10.2, 5.0, 60.7, 44.0), (0, 0, 100, 50), (70, 10, 99, 20)]
    out = seg.segment([_req(img, b) for b in boxes])
    for res, b in zip(out, boxes, strict=True):
        assert res is not None and res.mask.shape == (h, w)
        np.testing.assert_array_equal(res.mask, _box_mask((h, w), b))
        assert res.score == pytest.approx(1.0)


def test_clipseg_random_model_batches_and_crops(models):
    seg = SEGMENTERS.create(f"clipseg:{models['clipseg']}", batch_size=2, mask_threshold=0.3)
    img = _image(64, 48)
    boxes = [(4, 4, 40, 60), (0, 0, 20, 20), (10, 30, 48, 64)]
    out = seg.segment([_req(img, b, part=p) for b, p in zip(boxes, ["handle", "rim", "body"], strict=True)])
    assert len(out) == 3
    for res, b in zip(out, boxes, strict=True):
        if res is not None:
            assert res.mask.shape == (64, 48)
            assert not (res.mask & ~_box_mask((64, 48), b)).any()
    assert seg.prompt(_req(img, boxes[0], obj="mug", part="handle")) == "a mug handle"
    whole = SEGMENTERS.create(f"clipseg:{models['clipseg']}", crop=False, mask_threshold=0.3)
    assert len(whole.segment([_req(img, boxes[0])])) == 1


def test_clipseg_empty_heatmap_is_no_mask(models):
    seg = SEGMENTERS.create(f"clipseg:{models['clipseg-none']}")
    assert seg.segment([_req(_image(40, 40), (0, 0, 40, 40))]) == [None]
    with pytest.raises(SpecError, match="mask_threshold"):
        SEGMENTERS.create(f"clipseg:{models['clipseg']}", mask_threshold=-1)
    with pytest.raises(SpecError, match="text_template"):
        SEGMENTERS.create(f"clipseg:{models['clipseg']}", text_template="{object}")


# -- SAM 3 and VLPart: clear errors where they cannot run ------------------------------------------------


def test_sam3_without_torchvision_says_what_to_install():
    from stages.segment.sam3 import sam3_missing

    why = sam3_missing()
    if why is None:
        pytest.skip("SAM 3 can run here")
    with pytest.raises(SpecError, match="sam3 cannot run") as err:
        SEGMENTERS.create("sam3:facebook/sam3")
    assert "torchvision" in str(err.value) or "Sam3Model" in str(err.value)


def test_vlpart_without_detectron2_says_what_to_install():
    from stages.segment.vlpart import vlpart_missing

    if not vlpart_missing():
        pytest.skip("detectron2 and VLPart are installed here")
    with pytest.raises(SpecError, match="detectron2") as err:
        SEGMENTERS.create("vlpart:configs/swinbase.yaml,models/swinbase.pth")
    assert "not on PyPI" in str(err.value) and "pip install" in str(err.value)


def test_vlpart_spec_argument_is_checked(tmp_path):
    from stages.segment.vlpart import parse_arg

    with pytest.raises(SpecError, match="CONFIG.yaml,WEIGHTS.pth"):
        parse_arg("only-one.yaml")
    cfg = tmp_path / "c.yaml"
    cfg.write_text("MODEL: {}\n")
    with pytest.raises(SpecError, match="weights file not found"):
        parse_arg(f"{cfg},{tmp_path / 'w.pth'}")
    (tmp_path / "w.pth").write_bytes(b"")
    assert parse_arg(f"{cfg}, {tmp_path / 'w.pth'}") == (cfg, tmp_path / "w.pth")


def test_sam_part_detector_inherits_the_run_detectors_options(models):
    run = {"context": run_ctx(f"owlv2:{models['owlv2']}", threshold=0.3, batch_size=8)}
    seg = SEGMENTERS.create(f"sam:{models['sam']}", **run)
    assert seg.part_detector.threshold == 0.3  # batch_size is the detect stage's own, not inherited
    assert SEGMENTERS.create(f"sam:{models['sam']}", part_threshold=0.7, **run).part_detector.threshold == 0.7
    own = SEGMENTERS.create(f"sam:{models['sam']}", part_detector=f"owlv2:{models['owlv2']}", **run)
    assert own.part_detector.threshold == 0.5  # an explicit part_detector does not inherit
    # the other segmenters are built with the run context too (their factories do not take it)
    SEGMENTERS.create(f"clipseg:{models['clipseg']}", **run)


# -- the whole-object request (part name "") --------------------------------------------------------------


def test_sam_whole_object_request_is_the_box_prompt_alone(models):
    seg = SEGMENTERS.create(f"sam:{models['sam']}", context=run_ctx(f"owlv2:{models['owlv2-eager']}"),
                            mask_threshold=-1e9)
    seg.setup()
    asked = []
    detect = seg.part_detector.detect
    seg.part_detector.detect = lambda reqs: asked.extend(reqs) or detect(reqs)
    h, w = 48, 90
    img = _image(h, w)
    box = (10.5, 4.0, 61.2, 40.0)
    whole, _ = seg.segment([_req(img, box, part=""), _req(img, box)])
    assert len(asked) == 1  # only the part request went to the part detector
    assert isinstance(whole, PartMask) and whole.mask.any()
    np.testing.assert_array_equal(whole.mask, _box_mask((h, w), box))  # all-on logits, clipped to the box
    assert 0.0 <= whole.score <= 1.0


def test_text_segmenters_ask_for_the_object_by_its_name(models):
    from stages.segment.base import part_phrase

    seg = SEGMENTERS.create(f"clipseg:{models['clipseg']}", text_template="{object} {part} of it")
    img = _image(20, 20)
    assert seg.prompt(_req(img, (0, 0, 10, 10), part="")) == "a mug"  # the template is for parts
    assert seg.prompt(_req(img, (0, 0, 10, 10))) == "mug handle of it"
    assert part_phrase("mug", "") == "a mug"  # sam3's and vlpart's text
    out = SEGMENTERS.create(f"clipseg:{models['clipseg-all']}").segment([_req(img, (2, 3, 12, 15), part="")])
    np.testing.assert_array_equal(out[0].mask, _box_mask((20, 20), (2, 3, 12, 15)))
