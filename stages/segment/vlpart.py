"""`vlpart:CONFIG,WEIGHTS`: the paper's model (VLPart on detectron2) as segmenter, where installed.

The vocabulary is the one phrase per request, encoded as VLPart's demo does ("a " + "mug:handle".replace(":",
" ")) with VLPart's own CLIP text encoder; text embeddings are cached per phrase. The best-scoring instance
mask inside the object's box is the part. The same model detects objects: stages/detect/vlpart.py. The
model itself (and what to install) is stages/vlpart_model.py.
"""

from __future__ import annotations

from typing import Any

from stages.segment.base import SEGMENTERS, PartMask, PartRequest
from stages.segment.sam3 import pick_instance
from stages.vlpart_model import INSTALL_HINT, VLPartModel, parse_arg, vlpart_missing

__all__ = ["INSTALL_HINT", "VLPartSegmenter", "parse_arg", "vlpart_missing"]


class VLPartSegmenter(VLPartModel):
    def __init__(self, arg: str, **options: Any):
        super().__init__("segmenter", arg, options)

    def segment(self, requests: list[PartRequest]) -> list[PartMask | None]:
        out: list[PartMask | None] = []
        for req in requests:
            if req.whole_object:
                name = req.object_name  # the whole-object request: the object's own name
            else:
                name = f"{req.object_name}:{req.part_name}" if req.object_name else req.part_name
            pred = self.predict(req.image, [name])
            if len(pred) == 0 or not pred.has("pred_masks"):
                out.append(None)
                continue
            hit = pick_instance(pred.pred_masks.numpy(), pred.scores.numpy(), req.object_box,
                                int(self.opts["min_pixels"]))
            out.append(None if hit is None else PartMask(*hit))
        return out


@SEGMENTERS.register("vlpart")
def make(arg: str, **options: Any) -> VLPartSegmenter:
    return VLPartSegmenter(arg, **options)
