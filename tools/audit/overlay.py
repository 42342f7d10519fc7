"""Drawing one record onto its image: detections, the chosen object's box, the part mask, the grasps.

Grasps use the record's image-plane fields (GRASP_STRUCT center_px, angle, width_px): the line between
the two contacts, a short jaw line across each contact, and a dot at the centre. The best-scored grasp
is red, the others yellow.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from schemas.rle import decode_mask

# BGR colours.
MASK = (60, 200, 60)
OBJECT = (0, 165, 255)
DETECTION = (190, 190, 190)
BEST_GRASP = (0, 0, 255)
GRASP = (0, 230, 255)
MAX_GRASPS = 10


@dataclass
class Overlay:
    image: np.ndarray  # HxWx3 uint8 BGR, ready for cv2.imwrite
    notes: list[str] = field(default_factory=list)  # what could not be drawn, and why


def _canvas(rec: dict[str, Any], note: str) -> np.ndarray:
    h, w = rec.get("image_height") or 0, rec.get("image_width") or 0
    if not (h and w) and rec.get("mask"):
        h, w = rec["mask"]["size"]
    h, w = (h or 480), (w or 640)
    img = np.full((h, w, 3), 90, np.uint8)
    cv2.putText(img, note, (10, h // 2), cv2.FONT_HERSHEY_SIMPLEX, max(0.5, w / 900), (255, 255, 255), 1, cv2.LINE_AA)
    return img


def _label(img: np.ndarray, text: str, x: float, y: float, color: tuple[int, int, int]) -> None:
    font, scale, thick = cv2.FONT_HERSHEY_SIMPLEX, 0.45, 1
    (tw, th), base = cv2.getTextSize(text, font, scale, thick)
    x0 = int(min(max(x, 0), max(img.shape[1] - tw - 4, 0)))
    y0 = int(max(y, th + base + 2))
    cv2.rectangle(img, (x0, y0 - th - base - 2), (x0 + tw + 4, y0), color, -1)
    cv2.putText(img, text, (x0 + 2, y0 - base), font, scale, (0, 0, 0), thick, cv2.LINE_AA)


def _box(img: np.ndarray, box: list[float], s: float, color: tuple[int, int, int], thick: int, text: str) -> None:
    x0, y0, x1, y1 = (float(v) * s for v in box)
    cv2.rectangle(img, (round(x0), round(y0)), (round(x1), round(y1)), color, thick, cv2.LINE_AA)
    _label(img, text, x0, y0 - 1, color)


def _pt(x: float, y: float) -> tuple[int, int]:
    return round(x), round(y)


def draw_grasp(img: np.ndarray, grasp: dict[str, Any], s: float, color: tuple[int, int, int], thick: int) -> bool:
    """Draw one grasp from center_px/angle/width_px; False when it lacks those fields."""
    c, a, wpx = grasp.get("center_px"), grasp.get("angle"), grasp.get("width_px")
    if c is None or a is None or wpx is None or not all(map(math.isfinite, [*c, a, wpx])):
        return False
    cx, cy = c[0] * s, c[1] * s
    half = max(wpx * s / 2.0, 2.0)
    dx, dy = math.cos(a), math.sin(a)  # closing direction in the image
    nx, ny = -dy, dx  # along the jaws
    jaw = max(6.0, 0.35 * half * 2)
    p1, p2 = (cx - dx * half, cy - dy * half), (cx + dx * half, cy + dy * half)
    cv2.line(img, _pt(*p1), _pt(*p2), color, 1, cv2.LINE_AA)
    for px, py in (p1, p2):
        cv2.line(
            img,
            _pt(px - nx * jaw / 2, py - ny * jaw / 2),
            _pt(px + nx * jaw / 2, py + ny * jaw / 2),
            color,
            thick + 1,
            cv2.LINE_AA,
        )
    cv2.circle(img, _pt(cx, cy), thick + 2, color, -1, cv2.LINE_AA)
    return True


def render(rgb: np.ndarray | None, rec: dict[str, Any], max_side: int = 640, missing: str = "") -> Overlay:
    """The overlay of one record on its RGB image (HxWx3 uint8 RGB; None draws a grey placeholder)."""
    notes: list[str] = []
    if rgb is None:
        notes.append(missing or "image not found")
        base = _canvas(rec, notes[-1])
    else:
        base = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    h, w = base.shape[:2]
    s = min(1.0, max_side / max(h, w))
    img = cv2.resize(base, (round(w * s), round(h * s)), interpolation=cv2.INTER_AREA) if s < 1.0 else base.copy()

    rle = rec.get("mask")
    if rle:
        mask = decode_mask(rle)
        if mask.shape != (h, w):
            notes.append(f"mask is {mask.shape[1]}x{mask.shape[0]}, the image {w}x{h}: resized to draw")
        mask = cv2.resize(mask.astype(np.uint8), (img.shape[1], img.shape[0]), interpolation=cv2.INTER_NEAREST) > 0
        tint = np.array(MASK, np.float32)
        img[mask] = (0.5 * img[mask].astype(np.float32) + 0.5 * tint).astype(np.uint8)
        contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(img, contours, -1, MASK, 1, cv2.LINE_AA)

    chosen = rec.get("object_box")
    for det in rec.get("detections") or []:
        if det.get("box") is None or (chosen is not None and list(det["box"]) == list(chosen)):
            continue
        _box(img, det["box"], s, DETECTION, 1, f"{det.get('label')} {det.get('score') or 0:.2f}")
    if chosen is not None:
        score = rec.get("object_score")
        text = f"{rec.get('object_label') or 'object'}" + (f" {score:.2f}" if score is not None else "")
        _box(img, chosen, s, OBJECT, 2, text)

    grasps = sorted(rec.get("grasps") or [], key=lambda g: -(g.get("score") or 0.0))
    skipped = 0
    for i, g in enumerate(reversed(grasps[:MAX_GRASPS])):
        best = i == min(len(grasps), MAX_GRASPS) - 1
        skipped += not draw_grasp(img, g, s, BEST_GRASP if best else GRASP, 2 if best else 1)
    if skipped:
        notes.append(f"{skipped} grasp(s) lack center_px/angle/width_px and are not drawn")
    if len(grasps) > MAX_GRASPS:
        notes.append(f"{MAX_GRASPS} best of {len(grasps)} grasps drawn")
    return Overlay(img, notes)
