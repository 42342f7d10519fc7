"""The one Detections type every detector converges on, and the detector protocol."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from stages.base import Resources, Row
from stages.registry import Registry


@dataclass
class Detections:
    """N labelled boxes in original image pixels (x0, y0, x1, y1)."""

    boxes: np.ndarray = field(default_factory=lambda: np.zeros((0, 4), np.float32))
    scores: np.ndarray = field(default_factory=lambda: np.zeros((0,), np.float32))
    labels: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.boxes = np.asarray(self.boxes, dtype=np.float32).reshape(-1, 4)
        self.scores = np.asarray(self.scores, dtype=np.float32).reshape(-1)
        self.labels = [str(x) for x in self.labels]
        n = len(self.boxes)
        if len(self.scores) != n or len(self.labels) != n:
            raise ValueError(f"Detections: {n} boxes, {len(self.scores)} scores, {len(self.labels)} labels")

    def __len__(self) -> int:
        return len(self.boxes)

    def select(self, keep: np.ndarray | list[int]) -> Detections:
        idx = np.asarray(keep, dtype=np.int64).reshape(-1)
        return Detections(self.boxes[idx], self.scores[idx], [self.labels[i] for i in idx])

    def above(self, threshold: float) -> Detections:
        return self.select(np.flatnonzero(self.scores >= threshold))

    def clip(self, height: int, width: int) -> Detections:
        b = self.boxes.copy()
        b[:, [0, 2]] = b[:, [0, 2]].clip(0, width)
        b[:, [1, 3]] = b[:, [1, 3]].clip(0, height)
        return Detections(b, self.scores, self.labels)

    def nms_per_label(self, iou_threshold: float = 0.5) -> Detections:
        """Greedy non-maximum suppression within each label; result sorted by score."""
        keep: list[int] = []
        for label in dict.fromkeys(self.labels):
            idx = [i for i, lab in enumerate(self.labels) if lab == label]
            keep.extend(_nms(self.boxes[idx], self.scores[idx], iou_threshold, idx))
        keep.sort(key=lambda i: -float(self.scores[i]))
        return self.select(keep)

    def to_rows(self) -> list[dict[str, Any]]:
        """As schemas.record.DETECTION_STRUCT rows."""
        return [
            {"label": lab, "score": float(s), "box": [float(v) for v in b]}
            for b, s, lab in zip(self.boxes, self.scores, self.labels, strict=True)
        ]


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU between every box of a (N,4) and b (M,4)."""
    lt = np.maximum(a[:, None, :2], b[None, :, :2])
    rb = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.prod(np.clip(rb - lt, 0, None), axis=2)
    area_a = np.prod(np.clip(a[:, 2:] - a[:, :2], 0, None), axis=1)
    area_b = np.prod(np.clip(b[:, 2:] - b[:, :2], 0, None), axis=1)
    return inter / np.maximum(area_a[:, None] + area_b[None, :] - inter, 1e-12)


def _nms(boxes: np.ndarray, scores: np.ndarray, thr: float, index: list[int]) -> list[int]:
    order = np.argsort(-scores, kind="stable")
    keep: list[int] = []
    while len(order):
        i = order[0]
        keep.append(index[i])
        if len(order) == 1:
            break
        ious = box_iou(boxes[i : i + 1], boxes[order[1:]])[0]
        order = order[1:][ious <= thr]
    return keep


@dataclass
class DetectRequest:
    image: np.ndarray  # HxWx3 uint8 RGB
    names: list[str]  # object names to look for
    row: Row  # the record (for backends that read annotations)


class Detector(Protocol):
    spec: str
    resources: Resources
    threshold: float

    def setup(self) -> None: ...

    def detect(self, requests: list[DetectRequest]) -> list[Detections]: ...

    def info(self) -> dict[str, Any]:
        """Recorded per record: checkpoint path or revision, thresholds."""
        ...


DETECTORS: Registry[Detector] = Registry("detector")
DETECTORS.register_lazy("gt", "stages.detect.gt")
DETECTORS.register_lazy("owlv2", "stages.detect.owlv2")
DETECTORS.register_lazy("grounding-dino", "stages.detect.grounding_dino")
DETECTORS.register_lazy("vlpart", "stages.detect.vlpart")
