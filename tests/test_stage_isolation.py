"""A batch that fails is retried row by row from the rows as they were, so one bad item fails alone."""

from __future__ import annotations

import numpy as np

from schemas.record import new_record
from schemas.status import Status
from stages.base import Resources
from stages.ground.table import TableGrounder
from stages.segment.base import PartMask
from stages.segment.stage import SegmentStage


class FailsOnB:
    spec = "test"
    resources = Resources()

    def setup(self) -> None:
        pass

    def segment(self, requests):
        if any(r.row["item_id"] == "b" for r in requests):
            raise RuntimeError("boom")
        return [PartMask(np.ones((4, 4), bool), 1.0) for _ in requests]

    def info(self):
        return {}


def _row(item_id, tmp_path):
    import cv2

    path = tmp_path / f"{item_id}.png"
    cv2.imwrite(str(path), np.zeros((4, 4, 3), np.uint8))
    rec = new_record({"item_id": item_id, "rgb_path": str(path), "objects": ["mug"]}, "grasp")
    rec.update(object_label="mug", object_box=[0.0, 0.0, 4.0, 4.0], detections=[])
    return rec


def test_one_failing_row_does_not_spoil_the_others(tmp_path):
    stage = SegmentStage(FailsOnB(), TableGrounder("table:builtin", "builtin"))
    stage.setup()
    a, b = stage([_row("a", tmp_path), _row("b", tmp_path)])
    assert a["status"] == Status.PENDING.value and a["part"] == "handle" and a["parts_tried"] == ["handle"]
    assert b["status"] == Status.ERROR.value and "RuntimeError: boom" in b["error"]
    assert b["parts_tried"] == []
