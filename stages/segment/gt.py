"""`gt`: the part mask is the ground-truth region of the task (UMD label id, or AGD20K GT > 0).

The whole-object request gets label > 0 inside the box, or the box itself where the label map has no
object pixels there."""

from __future__ import annotations

from typing import Any

from schemas.vocab import UMD_AFFORDANCE_IDS
from stages.base import Resources
from stages.segment.base import SEGMENTERS, PartMask, PartRequest, any_in_box, box_mask, cleared_outside
from storage.datafiles import load_label
from storage.errors import InputError, SpecError


class GroundTruthSegmenter:
    """Ignores the part name: the annotation is the answer. Used to export dataset labels as records."""

    resources = Resources(num_cpus=0.25, batch_size=32)
    name_blind = True  # the whole-object check cannot re-prompt its way to another mask

    def __init__(self, spec: str = "gt"):
        self.spec = spec

    def setup(self) -> None:
        pass

    def segment(self, requests: list[PartRequest]) -> list[PartMask | None]:
        out: list[PartMask | None] = []
        for req in requests:
            path = req.row.get("label_path")
            label = load_label(path, req.image.shape[:2], copy=False)  # only read
            if req.whole_object:
                mask = cleared_outside(label > 0, req.object_box)
                has_pixels = any_in_box(mask, req.object_box)
                out.append(PartMask(mask if has_pixels else box_mask(label.shape, req.object_box), 1.0, cleared=True))
                continue
            if str(path).endswith(".mat"):
                if req.task not in UMD_AFFORDANCE_IDS:
                    raise InputError(f"task {req.task!r} has no UMD label id (label file {path})")
                mask = label == UMD_AFFORDANCE_IDS[req.task]
            else:
                mask = label > 0
            mask = cleared_outside(mask, req.object_box)  # a new array: cleared in place
            out.append(PartMask(mask, 1.0, cleared=True) if any_in_box(mask, req.object_box) else None)
        return out

    def info(self) -> dict[str, Any]:
        return {"spec": self.spec, "source": "ground-truth label map"}


@SEGMENTERS.register("gt")
def make(arg: str, **options: Any) -> GroundTruthSegmenter:
    for key in ("batch_size", "device"):  # shared [segmenter] keys that mean nothing for ground truth
        options.pop(key, None)
    if options:
        raise SpecError(f"[segmenter] unknown key {sorted(options)[0]!r} for the gt segmenter")
    return GroundTruthSegmenter("gt" + (f":{arg}" if arg else ""))
