"""`gt`: the object's box from the union of the ground-truth label map; label from the manifest."""

from __future__ import annotations

from typing import Any

from schemas.rle import pixel_bounds
from stages.base import Resources
from stages.detect.base import DETECTORS, Detections, DetectRequest
from storage.datafiles import load_label
from storage.errors import SpecError


class GroundTruthDetector:
    # 64 items a batch: the per-batch costs (a shard written and committed, Ray's hand-offs) are halved against
    # 32, and a batch's files still fit the decode cache (storage/datafiles.py) up to ~720p images.
    resources = Resources(num_cpus=0.25, batch_size=64)
    threshold = 0.0

    def __init__(self, spec: str = "gt"):
        self.spec = spec

    def setup(self) -> None:
        pass

    def detect(self, requests: list[DetectRequest]) -> list[Detections]:
        out = []
        for req in requests:
            h, w = req.image.shape[:2]
            label = load_label(req.row.get("label_path"), (h, w), copy=False)
            box = pixel_bounds(label > 0)
            if box is None or not req.names:
                out.append(Detections())
                continue
            out.append(Detections([list(box)], [1.0], [req.names[0]]))
        return out

    def info(self) -> dict[str, Any]:
        return {"spec": self.spec, "source": "ground-truth label map"}


@DETECTORS.register("gt")
def make(arg: str, **options: Any) -> GroundTruthDetector:
    for key in ("threshold", "nms_iou", "batch_size", "device"):
        options.pop(key, None)  # shared [detector] keys that mean nothing for ground truth
    if options:
        raise SpecError(f"[detector] unknown key {sorted(options)[0]!r} for the gt detector")
    return GroundTruthDetector("gt" + (f":{arg}" if arg else ""))
