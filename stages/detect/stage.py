"""The detect stage: manifest items in, one pending record per (item, task) out, with detections."""

from __future__ import annotations

from collections import defaultdict

from schemas.record import new_record
from schemas.status import Status
from stages.base import Batch, Row, Stage, fail
from stages.detect.base import Detector, DetectRequest
from storage.datafiles import (
    DEFAULT_MAX_IMAGE_PIXELS,
    check_depth,
    load_label,
    load_rgb,
    set_max_image_pixels,
)
from storage.errors import InputError, ItemError


def check_inputs(item: Row, shape: tuple[int, int]) -> None:
    """Fail an item early, with every one of its records, when a file it names is missing or wrong."""
    if item.get("depth_path"):
        check_depth(item["depth_path"], shape)
    if item.get("label_path"):
        load_label(item["label_path"], shape, copy=False)  # decoded (and cached) for the detector


class DetectStage(Stage):
    name = "detect"
    reads = ("item_id", "tasks", "rgb_path", "depth_path", "label_path", "objects")  # manifest rows
    # New records: the manifest's columns copied in (new_record), their defaults, image size, detections.
    writes = ("item_id", "task", "source", "split", "rgb_path", "depth_path", "label_path", "intrinsics",
              "objects", "image_width", "image_height", "detections", "backends", "parts_tried", "part_reasons",
              "part_round", "grasps", "prompt_keys")

    def __init__(
        self,
        detector: Detector,
        backends: dict[str, str],
        vocabulary: list[str] | tuple[str, ...] = (),
        max_image_pixels: int = DEFAULT_MAX_IMAGE_PIXELS,
    ):
        self.detector = detector
        self.max_image_pixels = max_image_pixels
        self.resources = detector.resources
        self.backends = backends
        self.vocabulary = list(vocabulary)
        self._info: dict = {}

    def setup(self) -> None:
        # The limit of this worker's loaders (storage.datafiles), set where the items enter the run.
        set_max_image_pixels(self.max_image_pixels)
        self.detector.setup()
        self._info = {"detector": self.detector.info()}

    def info(self) -> dict:
        return self._info

    def expand(self, items: Batch) -> Batch:
        """One pending record per (item, task)."""
        records = []
        for item in items:
            for task in item.get("tasks") or []:
                rec = new_record(item, task)
                rec["backends"] = self.backends
                records.append(rec)
        return records

    def __call__(self, batch: Batch) -> Batch:
        return super().__call__(self.expand(batch))

    def process(self, rows: Batch) -> None:
        groups: dict[str, list[Row]] = defaultdict(list)
        for r in rows:
            groups[r["item_id"]].append(r)
        requests, owners = [], []
        for recs in groups.values():
            first = recs[0]
            try:
                # Each file's header (size, pixel limit, format) is checked from its bytes before it is
                # decoded (storage/datafiles.py); the rgb first, whose size the depth and label must have.
                image = load_rgb(first["rgb_path"], copy=False)  # read-only: shared with the later stages
                check_inputs(first, image.shape[:2])
                names = list(first.get("objects") or self.vocabulary)
                if not names:
                    raise InputError(
                        f"item {first['item_id']}: no object names (manifest 'objects' or [detector] vocabulary)"
                    )
            except ItemError as exc:
                for r in recs:
                    fail(r, exc)
                continue
            for r in recs:
                r["image_height"], r["image_width"] = int(image.shape[0]), int(image.shape[1])
                r["objects"] = names
            requests.append(DetectRequest(image=image, names=names, row=first))
            owners.append(recs)
        if not requests:
            return
        results = self.detector.detect(requests)
        for recs, dets in zip(owners, results, strict=True):
            rows_ = dets.to_rows()
            for r in recs:
                r["detections"] = rows_
                if not rows_:
                    r["status"] = Status.NO_OBJECT.value
                    r["error"] = f"no detection of {r['objects']} above threshold {self.detector.threshold}"
