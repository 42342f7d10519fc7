"""An edited COCO file back into a run: images carry `item_id`, annotations carry `task`.

For every record whose image is in the file: an annotation (item_id, task) gives the reviewed mask (several
are merged); a record that had a mask and has no annotation any more was deleted, so it is rejected.
Records whose image is not in the file are unreviewed. Segmentations: RLE (compressed or not) or polygons.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from pycocotools import mask as mask_utils

from storage.errors import InputError
from tools.export.label_studio_brush import MAX_PIXELS
from tools.review.apply import Key, Verdict
from tools.review.files import read_json

MAX_POLYGON_POINTS = 1 << 20


def compressed_counts(text: str, where: str) -> list[int]:
    """The run lengths of a compressed COCO RLE string (pycocotools' rleFrString, in Python).

    pycocotools' decoder trusts the counts: runs adding up past height*width write past its buffer. So
    the counts are read and checked here first.
    """
    counts: list[int] = []
    p, n = 0, len(text)
    while p < n:
        x, k, more = 0, 0, True
        while more:
            if p >= n:
                raise InputError(f"{where}: RLE counts string ends inside a number")
            c = ord(text[p]) - 48
            if not 0 <= c < 64:
                raise InputError(f"{where}: RLE counts string has a character out of range at {p}")
            x |= (c & 0x1F) << (5 * k)
            more = bool(c & 0x20)
            p, k = p + 1, k + 1
            if not more and c & 0x10:
                x |= -1 << (5 * k)
        if len(counts) > 2:
            x += counts[-2]
        counts.append(x)
    return counts


def _segmentation(seg: Any, h: int, w: int, where: str) -> np.ndarray:
    if isinstance(seg, dict):
        size, counts = seg.get("size"), seg.get("counts")
        if not (isinstance(size, list) and [int(v) for v in size] == [h, w]):
            raise InputError(f"{where}: RLE size {size} differs from the image's [{h}, {w}]")
        if isinstance(counts, list):
            if not all(isinstance(c, int) and c >= 0 for c in counts) or sum(counts) != h * w:
                raise InputError(f"{where}: uncompressed RLE counts must be non-negative and sum to {h * w}")
            rle = mask_utils.frPyObjects({"size": [h, w], "counts": counts}, h, w)
        elif isinstance(counts, str):
            runs = compressed_counts(counts, where)
            if any(r < 0 for r in runs) or sum(runs) != h * w:
                raise InputError(f"{where}: RLE counts must be non-negative and sum to {h * w}")
            rle = {"size": [h, w], "counts": counts.encode("ascii")}
        else:
            raise InputError(f"{where}: RLE 'counts' must be a string or a list of ints")
        try:
            m = mask_utils.decode(rle)
        except Exception as exc:  # pycocotools raises bare errors on corrupt counts
            raise InputError(f"{where}: RLE cannot be decoded: {exc}") from exc
        if m.shape != (h, w):
            raise InputError(f"{where}: RLE decodes to {m.shape}, the image is {h}x{w}")
        return m.astype(bool)
    if isinstance(seg, list):
        polys = [p for p in seg if isinstance(p, list)]
        if len(polys) != len(seg) or any(len(p) < 6 or len(p) % 2 for p in polys):
            raise InputError(f"{where}: polygons must be lists of at least 3 x,y pairs")
        if sum(len(p) for p in polys) > MAX_POLYGON_POINTS:
            raise InputError(f"{where}: more than {MAX_POLYGON_POINTS} polygon coordinates")
        if not all(isinstance(v, int | float) for p in polys for v in p):
            raise InputError(f"{where}: polygon coordinates must be numbers")
        rles = mask_utils.frPyObjects([[float(v) for v in p] for p in polys], h, w)
        return mask_utils.decode(mask_utils.merge(rles)).astype(bool)
    raise InputError(f"{where}: 'segmentation' must be an RLE object or a list of polygons")


def read_coco(path: Path, had_mask: dict[Key, bool]) -> dict[Key, Verdict]:
    """Verdicts from a COCO file; `had_mask` says which records of the run had a mask (so were exported)."""
    data = read_json(path)
    source = f"coco:{path.name}"
    if not isinstance(data, dict) or not isinstance(data.get("images"), list):
        raise InputError(f"{path}: not a COCO file (no 'images' list)")
    anns = data.get("annotations", [])
    if not isinstance(anns, list):
        raise InputError(f"{path}: 'annotations' must be a list")
    images: dict[Any, tuple[str, int, int]] = {}
    for n, img in enumerate(data["images"]):
        where = f"{path}: images[{n}]"
        if not isinstance(img, dict) or not isinstance(img.get("item_id"), str):
            raise InputError(f"{where}: each image needs an 'item_id' string (written by `oval export coco`)")
        h, w = img.get("height"), img.get("width")
        if not (isinstance(h, int) and isinstance(w, int) and 0 < h and 0 < w and h * w <= MAX_PIXELS):
            raise InputError(f"{where}: width/height must be positive ints, at most {MAX_PIXELS} pixels")
        images[img.get("id")] = (img["item_id"], h, w)
    masks: dict[Key, np.ndarray] = {}
    for n, ann in enumerate(anns):
        where = f"{path}: annotations[{n}]"
        if not isinstance(ann, dict) or not isinstance(ann.get("task"), str):
            raise InputError(f"{where}: each annotation needs a 'task' string")
        if ann.get("image_id") not in images:
            raise InputError(f"{where}: image_id {ann.get('image_id')!r} is not among the images")
        item, h, w = images[ann["image_id"]]
        m = _segmentation(ann.get("segmentation"), h, w, where)
        key = (item, ann["task"])
        masks[key] = masks[key] | m if key in masks else m
    listed = {item for item, _, _ in images.values()}
    out: dict[Key, Verdict] = {key: Verdict("corrected", source, mask=m) for key, m in masks.items()}
    for key, had in had_mask.items():
        if key not in out and key[0] in listed and had:
            out[key] = Verdict("rejected", source, note="annotation deleted from the COCO file")
    return out
