"""The quality stage: after grasp, score every record (pending or not) from its masks (stages/quality/score.py).

With a cross segmenter (`[quality] cross_segmenter = "SPEC"`), the record's part is segmented again by that
second segmenter and the IoU of the two masks is a signal (`cross_disagree` below `min_cross_iou`).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from schemas.rle import decode_mask
from schemas.status import Status
from stages.base import Batch, Resources, Stage
from stages.quality.score import QualityThresholds, quality, read_signals, rle_window
from stages.segment.base import PartRequest, Segmenter, clip_to_box
from storage.datafiles import load_rgb


class QualityStage(Stage):
    name = "quality"
    reads = ("task", "rgb_path", "object_label", "object_box", "object_score", "part", "part_round", "mask",
             "mask_score", "object_mask", "grasps")
    writes = ("quality",)

    def __init__(self, thresholds: QualityThresholds | None = None, cross: Segmenter | None = None):
        self.thresholds = thresholds or QualityThresholds()
        self.cross = cross
        self.resources = cross.resources if cross is not None else Resources(num_cpus=0.25, batch_size=64)
        self._info: dict[str, Any] = {}

    def setup(self) -> None:
        if self.cross is not None:
            self.cross.setup()
        self._info = {"quality": {"cross_segmenter": self.cross.info() if self.cross is not None else None}}

    def info(self) -> dict[str, Any]:
        return self._info

    def __call__(self, batch: Batch) -> Batch:
        """Every record gets a score, whatever its status (a record without a mask scores 0)."""
        self._record_info(batch)
        for r in batch:
            r["stage_ms"] = dict(r.get("stage_ms") or {})
        start = time.perf_counter()
        if batch:
            self._process_isolated(batch)
            per_row = (time.perf_counter() - start) * 1000.0 / len(batch)
            for r in batch:
                r["stage_ms"][self.name] = r["stage_ms"].get(self.name, 0.0) + per_row
        return batch

    def _cross_masks(self, rows: Batch, masks: list[np.ndarray | None]) -> list[np.ndarray | None]:
        out: list[np.ndarray | None] = [None] * len(rows)
        if self.cross is None:
            return out
        images: dict[str, np.ndarray] = {}
        idx, requests = [], []
        for i, (row, mask) in enumerate(zip(rows, masks, strict=True)):
            if mask is None or not row.get("part") or row.get("object_box") is None:
                continue
            path = row["rgb_path"]
            if path not in images:
                images[path] = load_rgb(path, copy=False)
            idx.append(i)
            requests.append(PartRequest(images[path], row["object_label"] or "", row["part"],
                                        tuple(row["object_box"]), row["task"], row))
        if requests:
            for i, req, res in zip(idx, requests, self.cross.segment(requests), strict=True):
                out[i] = (np.zeros(masks[i].shape, dtype=bool) if res is None
                          else clip_to_box(res.mask, req.object_box))
        return out

    def process(self, rows: Batch) -> None:
        # The masks the segment stage of this actor just encoded are handed over, not decoded (schemas/rle.py).
        masks = [decode_mask(r["mask"], shared=True) if r.get("mask") else None for r in rows]
        crosses = self._cross_masks(rows, masks)
        objects: dict[tuple, np.ndarray] = {}  # an item's records share their object's mask: decoded once
        for row, mask, cross in zip(rows, masks, crosses, strict=True):
            if mask is None:
                row["quality"] = quality(None, self.thresholds)
                continue
            obj = None
            rles = [row["mask"]]
            if row.get("object_mask"):
                rle = row["object_mask"]
                key = (tuple(rle["size"]), rle["counts"])
                if key not in objects:
                    objects[key] = decode_mask(rle, shared=True)
                obj = objects[key]
                rles.append(rle)
            signals = read_signals(
                mask, obj, tuple(row["object_box"]) if row.get("object_box") is not None else None,
                detection_score=row.get("object_score"), mask_score=row.get("mask_score"),
                part_round=row.get("part_round") or 0,
                grasp_scores=[float(g["score"]) for g in row.get("grasps") or []], cross_mask=cross,
                window=rle_window(rles) if cross is None else None,
            )
            row["quality"] = quality(signals, self.thresholds, grasp_failed=row["status"] == Status.NO_GRASP.value)
