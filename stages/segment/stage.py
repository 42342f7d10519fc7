"""The segment stage: part prompt, segmentation of "<object> <part>", and the re-prompt loop.

Rounds are batched: every row's next part name is segmented in one call to the segmenter; rows
that got no mask ask the grounder for alternatives (up to `max_reprompts` rounds) and go again.

The whole-object check: before the first round, the object itself is segmented once per (image, object,
box) of the batch (the whole-object request, part name "") and kept as `object_mask`. A part mask whose
IoU with it is >= `max_part_iou` is rejected like an empty mask ("whole object" in `part_reasons`); when
every name gives the whole object, the first such mask is kept (some parts are the whole object).
`mode = "no_whole_object_check"` keeps the object mask but rejects nothing; neither does a segmenter whose
mask does not depend on the part name (`name_blind`, e.g. gt), since no other name could change it.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from functools import partial

import numpy as np

from schemas.rle import encode_mask
from schemas.status import Status
from stages.base import Batch, Row, Stage
from stages.ground.base import Grounder, GroundingError, PartChoice, check_mode, record_grounding_error
from stages.ground.vision import part_questions
from stages.segment.base import OBJECT_PART, PartMask, PartRequest, Segmenter, mask_iou, within_box
from storage.datafiles import load_rgb

REPROMPT_MODES = ("full", "no_whole_object_check")  # the modes that re-prompt
DEFAULT_MAX_PART_IOU = 0.85


@dataclass
class _PartSearch:
    row: Row
    queue: list[str] = field(default_factory=list)
    reason: str = ""
    round: int = 0
    done: bool = False
    object_mask: np.ndarray | None = None
    whole: tuple | None = None  # the first whole-object mask: (name, reason, round, mask, score)


def _inside_box(res: PartMask | None, box: tuple[float, float, float, float]) -> np.ndarray | None:
    """The answer's mask clipped to the object's box, or None for no answer or nothing inside the box. A
    plugin's answer without a `cleared` attribute is checked as not cleared."""
    return None if res is None else within_box(res.mask, box, getattr(res, "cleared", False))


class SegmentStage(Stage):
    name = "segment"
    reads = ("task", "rgb_path", "object_label", "object_box", "parts_tried", "part_reasons", "prompt_keys")
    writes = ("part", "part_reason", "parts_tried", "part_reasons", "part_round", "mask", "mask_score",
              "object_mask", "prompt_keys", "llm_raw")

    def __init__(self, segmenter: Segmenter, grounder: Grounder | None, mode: str = "full", max_reprompts: int = 2,
                 max_part_iou: float = DEFAULT_MAX_PART_IOU):
        check_mode(mode, grounder)
        if max_reprompts < 0:
            raise ValueError("[grounding] max_reprompts must be >= 0")
        if not 0.0 < max_part_iou <= 1.0:
            raise ValueError(f"[segmenter] max_part_iou must be in (0, 1], got {max_part_iou!r}")
        self.max_part_iou = float(max_part_iou)
        self.check_whole = mode != "no_whole_object_check" and not getattr(segmenter, "name_blind", False)
        self.segmenter = segmenter
        self.resources = segmenter.resources
        self.grounder = grounder
        self.mode = mode
        self.max_reprompts = max_reprompts if mode in REPROMPT_MODES else 0
        self._info: dict = {}

    def setup(self) -> None:
        self.segmenter.setup()
        if self.grounder is not None:
            self.grounder.setup()
        self._info = {"segmenter": self.segmenter.info(), "max_reprompts": self.max_reprompts,
                      "max_part_iou": self.max_part_iou if self.check_whole else None}

    def info(self) -> dict:
        return self._info

    def _ask(self, search: _PartSearch, ask) -> None:
        """Call the grounder, booking its time to the ground stage and its keys to the record."""
        start = time.perf_counter()
        try:
            choice: PartChoice = ask()
        except GroundingError as exc:
            record_grounding_error(search.row, exc)
            search.done = True
            return
        finally:
            search.row["stage_ms"]["ground"] = (
                search.row["stage_ms"].get("ground", 0.0) + (time.perf_counter() - start) * 1000.0
            )
        search.row["prompt_keys"] = [*search.row["prompt_keys"], *choice.prompt_keys]
        tried = search.row["parts_tried"]
        search.queue = [p for p in choice.parts if p not in tried]
        search.reason = choice.reason

    def _first_names(self, search: _PartSearch, question: tuple) -> None:
        row = search.row
        if self.mode == "vlm_only":
            search.queue, search.reason = [row["task"]], "vlm_only: the affordance word itself"
            return
        self._ask(search, lambda: self.grounder.choose_part(*question))

    def _next_round(self, search: _PartSearch) -> None:
        """No name of this round gave a mask: re-prompt for alternatives, or give up."""
        row = search.row
        if search.round >= self.max_reprompts:
            search.done = True
            return
        search.round += 1
        tried = list(row["parts_tried"])
        self._ask(search, lambda: self.grounder.alternatives(row["task"], row["object_label"], tried))
        if not search.done and not search.queue:
            search.done = True

    def _image(self, images: dict[str, np.ndarray], path: str) -> np.ndarray:
        if path not in images:
            images[path] = load_rgb(path, copy=False)  # read-only: the decode cache's, as the detector had it
        return images[path]

    def _object_masks(self, searches: list[_PartSearch], images: dict[str, np.ndarray]) -> None:
        """One whole-object request per (image, object, box) of the batch; each row keeps its object's mask."""
        keys: dict[tuple, list[_PartSearch]] = {}
        for s in searches:
            row = s.row
            if s.done or row.get("object_box") is None:
                continue
            keys.setdefault((row["rgb_path"], row["object_label"], tuple(row["object_box"])), []).append(s)
        if not keys:
            return
        requests = []
        for (path, label, box), group in keys.items():
            requests.append(PartRequest(self._image(images, path), label or "", OBJECT_PART, box,
                                        group[0].row["task"], group[0].row))
        for req, res, group in zip(requests, self.segmenter.segment(requests), keys.values(), strict=True):
            mask = _inside_box(res, req.object_box)
            if mask is None:
                continue
            rle = encode_mask(mask, keep=True)  # the quality stage reads it back (schemas/rle.py)
            for s in group:
                s.object_mask, s.row["object_mask"] = mask, rle

    def _is_whole(self, s: _PartSearch, mask: np.ndarray) -> float | None:
        """The part mask's IoU with the object mask when the check rejects it, else None."""
        if not self.check_whole or s.object_mask is None:
            return None
        iou = mask_iou(mask, s.object_mask)
        return iou if iou >= self.max_part_iou else None

    def process(self, rows: Batch) -> None:
        images: dict[str, np.ndarray] = {}
        searches = []
        questions = [()] * len(rows)
        if self.mode != "vlm_only":  # (task, object), with the object's crop for a vision grounder
            questions = part_questions(self.grounder, rows, images, partial(load_rgb, copy=False))
            self.grounder.prefetch([("choose_part", q) for q in questions])
        for row, question in zip(rows, questions, strict=True):
            search = _PartSearch(row)
            row["parts_tried"], row["part_reasons"] = list(row["parts_tried"] or []), list(row["part_reasons"] or [])
            self._first_names(search, question)
            if not search.done and not search.queue:
                search.done = True
            searches.append(search)
        self._object_masks(searches, images)
        while active := [s for s in searches if not s.done]:
            requests = []
            for s in active:
                path = s.row["rgb_path"]
                self._image(images, path)
                name = s.queue.pop(0)
                s.row["parts_tried"].append(name)
                s.row["part_reasons"].append(s.reason)
                obj = "" if self.mode == "vlm_only" else s.row["object_label"]
                requests.append(PartRequest(images[path], obj, name, tuple(s.row["object_box"]), s.row["task"], s.row))
            results = self.segmenter.segment(requests)
            for s, req, res in zip(active, requests, results, strict=True):
                mask = _inside_box(res, req.object_box)  # None: no mask, or nothing of it inside the box
                whole = self._is_whole(s, mask) if mask is not None else None
                if whole is not None:
                    if s.whole is None:
                        s.whole = (req.part_name, s.reason, s.round, mask, float(res.score))
                    s.row["part_reasons"][-1] = f"whole object (IoU {whole:.2f} with the object mask)"
                    if not s.queue:
                        self._next_round(s)
                elif mask is not None:
                    row = s.row
                    row["part"], row["part_reason"], row["part_round"] = req.part_name, s.reason, s.round
                    row["mask"], row["mask_score"] = encode_mask(mask, keep=True), float(res.score)
                    s.done = True
                elif not s.queue:
                    self._next_round(s)
        for s in searches:
            row = s.row
            if row["status"] == Status.PENDING.value and row["mask"] is None and s.whole is not None:
                # Every name gave the whole object: keep the first (quality flags it whole_object).
                name, reason, rnd, mask, score = s.whole
                row["part"], row["part_reason"], row["part_round"] = name, reason, rnd
                row["mask"], row["mask_score"] = encode_mask(mask, keep=True), score
            if row["status"] == Status.PENDING.value and row["mask"] is None:
                row["status"] = Status.NO_PART.value
                row["error"] = f"no mask for any part name tried: {row['parts_tried']}"

