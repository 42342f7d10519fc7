"""A batch that fails is retried row by row from the rows as they were, so one bad item fails alone."""

from __future__ import annotations

import numpy as np

from schemas.record import new_record
from schemas.status import Status
from stages.base import Resources, Stage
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


class MarksThenFails(Stage):
    """Appends to a column in place, then fails the batch when it holds item "b"."""

    name = "marks"
    writes = ("parts_tried",)

    def __init__(self):
        self.seen: list[list[str]] = []

    def process(self, rows):
        for r in rows:
            self.seen.append(list(r["parts_tried"]))
            r["parts_tried"].append("tried")
            r["part"] = "set by the failed attempt"  # not in `writes`: the contract says it is left alone
        if any(r["item_id"] == "b" for r in rows) and len(rows) > 1:
            raise RuntimeError("boom")


class UndeclaredMarks(MarksThenFails):
    writes = ()  # a plugin without a contract: every column is restored


def _plain(item_id):
    return new_record({"item_id": item_id, "rgb_path": f"{item_id}.png", "objects": ["mug"]}, "grasp")


def test_a_failed_batch_restores_the_written_columns_before_each_row_is_retried():
    stage = MarksThenFails()
    a, b = stage([_plain("a"), _plain("b")])
    assert stage.seen == [[], [], [], []]  # each retry starts from the row as it was, not the failed attempt's
    assert a["parts_tried"] == ["tried"] and b["parts_tried"] == ["tried"]
    assert a["status"] == b["status"] == Status.PENDING.value


def test_a_stage_without_a_contract_gets_every_column_restored():
    rows = [_plain("a"), _plain("b")]
    for r in rows:
        r.pop("part")  # a column the failed attempt adds is removed again before the retry

    class Check(UndeclaredMarks):
        def process(self, rows):
            assert all("part" not in r for r in rows)
            super().process(rows)

    a, b = Check()(rows)
    assert a["part"] == b["part"] == "set by the failed attempt"
    assert a["parts_tried"] == ["tried"] and b["parts_tried"] == ["tried"]
