"""A segmenter plugin (`tests.helpers.faulty_segmenter:SEED`) that wraps the `gt` segmenter and injects the
faults open-vocabulary models make, chosen per (item, task) by a hash, so that quality.score can be checked
against the truth (tools/bench/bench_quality.py, tests/test_quality.py).

Kinds (`fault_of`): `correct` (the ground truth), `whole_object` (the object's mask for the first part name;
later names get the truth, as a model that needed the better name would), `speckled` (a random third of the
part's pixels), `tiny` (a 3x3 square on the part), `spill` (the part plus the box's background). Every mask
has score 1.0: the segmenter's own score carries no information. Its `make` takes no run context.
"""

from __future__ import annotations

import zlib
from typing import Any

import numpy as np

from stages.base import Resources
from stages.segment.base import PartMask, PartRequest, box_mask
from stages.segment.gt import GroundTruthSegmenter
from storage.errors import SpecError

FAULTS = ("correct", "whole_object", "speckled", "tiny", "spill")


def fault_of(item_id: str, task: str, seed: int = 0) -> str:
    return FAULTS[zlib.crc32(f"{seed}/{item_id}/{task}".encode()) % len(FAULTS)]


class FaultySegmenter:
    resources = Resources(num_cpus=0.25, batch_size=32)

    def __init__(self, seed: int = 0):
        self.seed = seed
        self.spec = f"tests.helpers.faulty_segmenter:{seed}"
        self.gt = GroundTruthSegmenter()
        self.calls = 0  # requests answered (whole-object ones included)

    def setup(self) -> None:
        self.gt.setup()

    def _object(self, req: PartRequest) -> np.ndarray:
        whole = PartRequest(req.image, req.object_name, "", req.object_box, req.task, req.row)
        return self.gt.segment([whole])[0].mask

    def _fault(self, req: PartRequest, truth: np.ndarray) -> np.ndarray:
        row = req.row
        kind = fault_of(row["item_id"], req.task, self.seed)
        if kind == "whole_object" and len(row.get("parts_tried") or []) <= 1:
            return self._object(req)
        if kind == "speckled":
            rng = np.random.default_rng(zlib.crc32(f"{row['item_id']}/{req.task}".encode()))
            speckle = truth & (rng.random(truth.shape) < 1 / 3)
            return speckle if speckle.any() else truth
        if kind == "tiny":
            ys, xs = np.nonzero(truth)
            k = len(ys) // 2
            out = np.zeros_like(truth)
            out[max(ys[k] - 1, 0): ys[k] + 2, max(xs[k] - 1, 0): xs[k] + 2] = True
            return out
        if kind == "spill":
            return truth | (box_mask(truth.shape, req.object_box) & ~self._object(req))
        return truth

    def segment(self, requests: list[PartRequest]) -> list[PartMask | None]:
        self.calls += len(requests)
        out: list[PartMask | None] = []
        for req, res in zip(requests, self.gt.segment(requests), strict=True):
            if res is None or req.whole_object:
                out.append(res)
            else:
                out.append(PartMask(self._fault(req, res.mask), 1.0))
        return out

    def info(self) -> dict[str, Any]:
        return {"spec": self.spec, "faults": list(FAULTS)}


def make(arg: str, **options: Any) -> FaultySegmenter:
    for key in ("batch_size", "device"):
        options.pop(key, None)
    if options:
        raise SpecError(f"[segmenter] unknown key {sorted(options)[0]!r} for the faulty test segmenter")
    try:
        return FaultySegmenter(int(arg or 0))
    except ValueError:
        raise SpecError(f"[segmenter] tests.helpers.faulty_segmenter:{arg}: the argument is an integer seed") from None
