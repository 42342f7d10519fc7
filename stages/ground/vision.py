"""`[grounding] vision = true`: the part prompt goes with the object's crop, for a vision model.

The paper's LLM is text-only, so it cannot tell which part of *this* object does the task. With vision
on, the part question carries the object's crop (its detection box, longest side `vision_max_side`,
JPEG), sent as an `image_url` content part (a data URI) beside the prompt text. The crop's digest is part
of the question and of the store key, so such answers are kept per image, not per vocabulary.
"""

from __future__ import annotations

import base64
import hashlib
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

JPEG_QUALITY = 90
MIME = "image/jpeg"


@dataclass(frozen=True, eq=False)
class ImageCrop:
    """A JPEG crop; equal and hashed by its digest (a memo key holds 64 characters, not the image)."""

    jpeg: bytes = field(repr=False)
    width: int
    height: int
    digest: str = ""

    def __post_init__(self) -> None:
        if not self.digest:
            object.__setattr__(self, "digest", hashlib.sha256(self.jpeg).hexdigest())

    def __eq__(self, other: object) -> bool:
        return isinstance(other, ImageCrop) and other.digest == self.digest

    def __hash__(self) -> int:
        return hash(self.digest)

    def data_uri(self) -> str:
        return f"data:{MIME};base64,{base64.b64encode(self.jpeg).decode('ascii')}"

    def meta(self) -> dict[str, Any]:
        """What a store key and entry keep of the image: its digest and size, never its pixels."""
        return {"sha256": self.digest, "mime": MIME, "width": self.width, "height": self.height,
                "bytes": len(self.jpeg)}


def crop_object(image: np.ndarray, box: Any, max_side: int) -> ImageCrop:
    """The box [x0, y0, x1, y1] of an HxWx3 RGB image (clipped to it; the whole image without a box),
    scaled down so that its longest side is at most `max_side`, as JPEG."""
    h, w = image.shape[:2]
    if box is None:
        x0, y0, x1, y1 = 0, 0, w, h
    else:
        x0, y0 = max(0, int(np.floor(box[0]))), max(0, int(np.floor(box[1])))
        x1, y1 = min(w, int(np.ceil(box[2]))), min(h, int(np.ceil(box[3])))
        if x1 <= x0 or y1 <= y0:
            x0, y0, x1, y1 = 0, 0, w, h  # a degenerate box: the whole image, rather than nothing
    crop = image[y0:y1, x0:x1]
    longest = max(crop.shape[:2])
    if longest > max_side:
        scale = max_side / longest
        size = (max(1, round(crop.shape[1] * scale)), max(1, round(crop.shape[0] * scale)))
        crop = cv2.resize(crop, size, interpolation=cv2.INTER_AREA)
    ok, data = cv2.imencode(".jpg", cv2.cvtColor(np.ascontiguousarray(crop), cv2.COLOR_RGB2BGR),
                            [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:
        raise ValueError("the object crop could not be encoded as JPEG")
    return ImageCrop(data.tobytes(), int(crop.shape[1]), int(crop.shape[0]))


def vision_side(grounder: Any) -> int | None:
    """The longest crop side a grounder wants with its part question, or None (text only)."""
    if grounder is None:
        return None
    side = (grounder.info() or {}).get("vision_max_side")
    return int(side) if side else None


def part_questions(grounder: Any, rows: list[dict], images: dict[str, Any], load: Any) -> list[tuple]:
    """The choose_part arguments of each row: (task, object) or, for a vision grounder, (task, object, crop).
    `images` (path -> RGB array, filled with `load`) is shared with the caller, so nothing is read twice."""
    side = vision_side(grounder)
    out = []
    for row in rows:
        if side is None:
            out.append((row["task"], row["object_label"]))
            continue
        path = row["rgb_path"]
        if path not in images:
            images[path] = load(path)
        out.append((row["task"], row["object_label"], crop_object(images[path], row.get("object_box"), side)))
    return out
