"""The quality formula: signals read from a record's masks, flags from named thresholds, one score.

    score = 0                                                    when the record has no mask
    score = prod(penalty_<flag> for each raised flag) * inside_share * largest_share   otherwise

`inside_share` (the share of the part inside the object mask, 1 without an object mask) and
`largest_share` (the largest connected component's share of the part) keep the score continuous, so
that among records with the same flags the messier mask ranks first. No weights are learned: every
threshold and penalty is a named [quality] key (pipeline/config.py), documented in docs/quality.md.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any

import cv2
import numpy as np

from schemas.rle import mask_bounds, pixel_bounds
from stages.segment.base import box_pixels, mask_iou

FLAGS = ("no_mask", "whole_object", "tiny_part", "fragmented", "off_object", "low_detection", "low_mask_score",
         "reprompted", "no_grasp", "cross_disagree")


@dataclass
class QualityThresholds:
    whole_object_iou: float = 0.85  # part/object IoU at or above which the part is the whole object
    min_part_px: int = 64  # fewer part pixels: tiny_part
    min_box_share: float = 0.01  # part area / object-box area below this: tiny_part
    max_components: int = 3  # more connected components (8-connected): fragmented
    min_largest_share: float = 0.9  # largest component's share of the part below this: fragmented
    min_inside_share: float = 0.8  # share of the part inside the object mask below this: off_object
    min_detection: float = 0.3  # object detection score below this: low_detection
    min_mask_score: float = 0.3  # the segmenter's own score below this: low_mask_score
    min_cross_iou: float = 0.5  # IoU with the cross segmenter's mask below this: cross_disagree
    penalty_whole_object: float = 0.3
    penalty_tiny_part: float = 0.3
    penalty_fragmented: float = 0.4
    penalty_off_object: float = 0.3
    penalty_low_detection: float = 0.6
    penalty_low_mask_score: float = 0.7
    penalty_reprompted: float = 0.9
    penalty_no_grasp: float = 0.7
    penalty_cross_disagree: float = 0.4


# The checked range of each threshold (pipeline/config.py checks [quality] keys against these).
RANGES: dict[str, tuple[float, float]] = {
    f.name: ((0, 10**9) if f.name == "min_part_px" else (1, 10**6) if f.name == "max_components" else (0.0, 1.0))
    for f in fields(QualityThresholds)
}


@dataclass(frozen=True)
class Signals:
    detection_score: float | None
    mask_score: float | None
    part_px: int
    object_iou: float | None  # None without an object mask
    inside_share: float | None
    box_share: float | None  # part area / object-box area
    components: int
    largest_share: float
    part_round: int
    grasp_count: int
    best_grasp_score: float | None
    cross_iou: float | None  # None without a cross segmenter (or when it found no mask)


def components(mask: np.ndarray) -> tuple[int, float]:
    """(number of 8-connected components, the largest one's share of the mask's pixels)."""
    total = int(np.count_nonzero(mask))
    if total == 0:
        return 0, 0.0
    n, labels = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)  # areas counted below: no stats
    if n == 2:  # one component (most masks): it holds every pixel, no need to count its area
        return 1, 1.0
    areas = np.bincount(labels.ravel(), minlength=n)[1:]
    return int(n - 1), float(areas.max()) / total


def _window(masks: list[np.ndarray]) -> tuple[slice, slice]:
    """The smallest rows x columns window that holds every set pixel of the masks (empty when none is set):
    every count, IoU and component of the masks is the same inside it as in the whole image."""
    union = masks[0]
    for m in masks[1:]:
        union = union | m
    bounds = pixel_bounds(union)
    if bounds is None:
        return slice(0, 0), slice(0, 0)
    x0, y0, x1, y1 = bounds
    return slice(y0, y1), slice(x0, x1)


def rle_window(rles: list[dict[str, Any]]) -> tuple[slice, slice]:
    """`_window` of the masks of these RLEs, read from the RLEs' bounds (schemas/rle.py) without a pass over
    the pixels."""
    bounds = [b for b in (mask_bounds(r) for r in rles) if b is not None]
    if not bounds:
        return slice(0, 0), slice(0, 0)
    x0, y0 = min(b[0] for b in bounds), min(b[1] for b in bounds)
    x1, y1 = max(b[2] for b in bounds), max(b[3] for b in bounds)
    return slice(y0, y1), slice(x0, x1)


def box_area(shape: tuple[int, int], box: tuple[float, float, float, float]) -> int:
    """The pixels of `box_mask(shape, box)`, without drawing it."""
    x0, y0, x1, y1 = box_pixels(shape, box)
    return max(0, x1 - x0) * max(0, y1 - y0)


def read_signals(
    mask: np.ndarray, object_mask: np.ndarray | None, object_box: tuple[float, float, float, float] | None,
    *, detection_score: float | None = None, mask_score: float | None = None, part_round: int = 0,
    grasp_scores: list[float] | None = None, cross_mask: np.ndarray | None = None,
    window: tuple[slice, slice] | None = None,
) -> Signals:
    """The signals of a part mask. `window` (rows, columns), when the caller knows it, must hold every set
    pixel of the masks given (see `rle_window`); else it is found here."""
    box_px = box_area(mask.shape, object_box) if object_box is not None else 0
    # Masks are small parts of the image: everything below is measured on the window that holds them.
    win = window or _window([m for m in (mask, object_mask, cross_mask) if m is not None])
    mask = mask[win]
    object_mask = object_mask[win] if object_mask is not None else None
    cross_mask = cross_mask[win] if cross_mask is not None else None
    part_px = int(np.count_nonzero(mask))
    n, largest = components(mask)
    inside = object_iou = None
    if object_mask is not None:  # one intersection for both: the union is the two areas less it (mask_iou)
        overlap = int(np.count_nonzero(np.logical_and(mask, object_mask)))
        union = part_px + int(np.count_nonzero(object_mask)) - overlap
        inside = overlap / part_px if part_px else 0.0
        object_iou = overlap / union if union else 0.0
    scores = list(grasp_scores or [])
    return Signals(
        detection_score=detection_score, mask_score=mask_score, part_px=part_px,
        object_iou=object_iou,
        inside_share=inside, box_share=part_px / box_px if box_px else None,
        components=n, largest_share=largest, part_round=max(int(part_round), 0),
        grasp_count=len(scores), best_grasp_score=max(scores) if scores else None,
        cross_iou=mask_iou(mask, cross_mask) if cross_mask is not None else None,
    )


def flags_of(s: Signals, t: QualityThresholds, grasp_failed: bool = False) -> list[str]:
    """The raised flags, in FLAGS order."""
    raised = {
        "whole_object": s.object_iou is not None and s.object_iou >= t.whole_object_iou,
        "tiny_part": s.part_px < t.min_part_px or (s.box_share is not None and s.box_share < t.min_box_share),
        "fragmented": s.components > t.max_components or s.largest_share < t.min_largest_share,
        "off_object": s.inside_share is not None and s.inside_share < t.min_inside_share,
        "low_detection": s.detection_score is not None and s.detection_score < t.min_detection,
        "low_mask_score": s.mask_score is not None and s.mask_score < t.min_mask_score,
        "reprompted": s.part_round > 0,
        "no_grasp": grasp_failed,
        "cross_disagree": s.cross_iou is not None and s.cross_iou < t.min_cross_iou,
    }
    return [f for f in FLAGS if raised.get(f)]


def score_of(s: Signals, flags: list[str], t: QualityThresholds) -> float:
    score = 1.0
    for f in flags:
        score *= float(getattr(t, f"penalty_{f}"))
    score *= (1.0 if s.inside_share is None else s.inside_share) * s.largest_share
    return float(min(max(score, 0.0), 1.0))


def quality(s: Signals | None, t: QualityThresholds, grasp_failed: bool = False) -> dict[str, Any]:
    """The record's `quality` struct (schemas/record.py:QUALITY_STRUCT); `s` None = no mask."""
    if s is None:
        return {"score": 0.0, "flags": ["no_mask"]}
    flags = flags_of(s, t, grasp_failed)
    return {"score": score_of(s, flags, t), "flags": flags, **s.__dict__}
