"""`vlpart:CONFIG,WEIGHTS` as a detector: objects from the paper's model (VLPart detected objects too), the
vocabulary being the item's object names. The model is stages/vlpart_model.py (needs detectron2)."""

from __future__ import annotations

from typing import Any

from stages.detect.base import DETECTORS, Detections, DetectRequest
from stages.hf import check_range
from stages.vlpart_model import VLPartModel
from storage.errors import SpecError


class VLPartDetector(VLPartModel):
    """Objects from the VLPart model."""

    def __init__(self, arg: str, **options: Any):
        nms_iou = options.pop("nms_iou", 0.5)
        super().__init__("detector", arg, options)
        if not isinstance(nms_iou, (int, float)) or isinstance(nms_iou, bool):
            raise SpecError(f"[detector] nms_iou = {nms_iou!r}: expected a number")
        check_range("detector", "nms_iou", float(nms_iou), 0.0, 1.0)
        self.nms_iou = float(nms_iou)

    def detect(self, requests: list[DetectRequest]) -> list[Detections]:
        out = []
        for req in requests:
            if not req.names:
                out.append(Detections())
                continue
            pred = self.predict(req.image, list(req.names))
            dets = Detections(pred.pred_boxes.tensor.numpy(), pred.scores.numpy(),
                              [req.names[int(c)] for c in pred.pred_classes.numpy()])
            h, w = req.image.shape[:2]
            out.append(dets.above(self.threshold).clip(h, w).nms_per_label(self.nms_iou))
        return out


@DETECTORS.register("vlpart")
def make(arg: str, **options: Any) -> VLPartDetector:
    return VLPartDetector(arg, **options)
