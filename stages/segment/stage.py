"""The segment stage: part prompt, segmentation of "<object> <part>", and the re-prompt loop.

Rounds are batched: every row's next part name is segmented in one call to the segmenter; rows
that got no mask ask the grounder for alternatives (up to `max_reprompts` rounds) and go again.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

from schemas.rle import encode_mask
from schemas.status import Status
from stages.base import Batch, Row, Stage
from stages.ground.base import Grounder, GroundingError, PartChoice, check_mode, record_grounding_error
from stages.ground.vision import part_questions
from stages.segment.base import PartRequest, Segmenter, clip_to_box
from storage.datafiles import load_rgb


@dataclass
class _PartSearch:
    row: Row
    queue: list[str] = field(default_factory=list)
    reason: str = ""
    round: int = 0
    done: bool = False


class SegmentStage(Stage):
    name = "segment"
    reads = ("task", "rgb_path", "object_label", "object_box", "parts_tried", "part_reasons", "prompt_keys")
    writes = ("part", "part_reason", "parts_tried", "part_reasons", "part_round", "mask", "mask_score",
              "prompt_keys", "llm_raw")

    def __init__(self, segmenter: Segmenter, grounder: Grounder | None, mode: str = "full", max_reprompts: int = 2):
        check_mode(mode, grounder)
        if max_reprompts < 0:
            raise ValueError("[grounding] max_reprompts must be >= 0")
        self.segmenter = segmenter
        self.resources = segmenter.resources
        self.grounder = grounder
        self.mode = mode
        self.max_reprompts = max_reprompts if mode == "full" else 0
        self._info: dict = {}

    def setup(self) -> None:
        self.segmenter.setup()
        if self.grounder is not None:
            self.grounder.setup()
        self._info = {"segmenter": self.segmenter.info(), "max_reprompts": self.max_reprompts}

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

    def process(self, rows: Batch) -> None:
        images: dict[str, object] = {}
        searches = []
        questions = [()] * len(rows)
        if self.mode != "vlm_only":  # (task, object), with the object's crop for a vision grounder
            questions = part_questions(self.grounder, rows, images, load_rgb)
            self.grounder.prefetch([("choose_part", q) for q in questions])
        for row, question in zip(rows, questions, strict=True):
            search = _PartSearch(row)
            row["parts_tried"], row["part_reasons"] = list(row["parts_tried"] or []), list(row["part_reasons"] or [])
            self._first_names(search, question)
            if not search.done and not search.queue:
                search.done = True
            searches.append(search)
        while active := [s for s in searches if not s.done]:
            requests = []
            for s in active:
                path = s.row["rgb_path"]
                if path not in images:
                    images[path] = load_rgb(path)
                name = s.queue.pop(0)
                s.row["parts_tried"].append(name)
                s.row["part_reasons"].append(s.reason)
                obj = "" if self.mode == "vlm_only" else s.row["object_label"]
                requests.append(PartRequest(images[path], obj, name, tuple(s.row["object_box"]), s.row["task"], s.row))
            results = self.segmenter.segment(requests)
            for s, req, res in zip(active, requests, results, strict=True):
                mask = None if res is None else clip_to_box(res.mask, req.object_box)
                if mask is not None and mask.any():
                    row = s.row
                    row["part"], row["part_reason"], row["part_round"] = req.part_name, s.reason, s.round
                    row["mask"], row["mask_score"] = encode_mask(mask), float(res.score)
                    s.done = True
                elif not s.queue:
                    self._next_round(s)
        for s in searches:
            row = s.row
            if row["status"] == Status.PENDING.value and row["mask"] is None:
                row["status"] = Status.NO_PART.value
                row["error"] = f"no mask for any part name tried: {row['parts_tried']}"

