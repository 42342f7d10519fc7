"""What `[grounding] vision = true` costs per record, beside the text-only path, on one machine.

The real segment stage asks the part prompt for N records (one object, one task, each record its own
image with the object at another place), through a loopback chat-completions server (tests/llm_server.py),
with a segmenter that finds the first name (no re-prompt):

  text:   the part prompt is names only: one request for all N records (the rest are memo hits).
  vision: each record's crop (longest side vision_max_side, JPEG) goes with it: N requests.

Printed: the crop encode time per record, the request body sizes, the stage's time per record for both
(the fastest of --repeat alternated runs, after a warm-up that decodes the images), and their ratio. No
store (each run asks the server), so the figures are a first run's.

  .venv/bin/python tools/bench/bench_grounding_vision.py --records 200
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

import cv2  # noqa: E402
import numpy as np  # noqa: E402
from llm_server import LLMServer, NameSegmenter, PaperBrain  # noqa: E402

from schemas.record import new_record  # noqa: E402
from stages.ground.base import GROUNDERS  # noqa: E402
from stages.ground.vision import crop_object  # noqa: E402
from stages.segment.stage import SegmentStage  # noqa: E402
from storage.datafiles import load_rgb  # noqa: E402

TABLE = {("mug", "grasp"): ["handle"]}


class BoxSegmenter(NameSegmenter):
    """The test segmenter, masking the whole object box for a name it knows (the box lies anywhere)."""

    def segment(self, requests: list) -> list:
        from stages.segment.base import PartMask

        out = []
        for req in requests:
            if (req.object_name, req.part_name) in self.known:
                mask = np.zeros(req.image.shape[:2], dtype=bool)
                x0, y0, x1, y1 = (int(v) for v in req.object_box)
                mask[y0:y1, x0:x1] = True
                out.append(PartMask(mask, 0.9))
            else:
                out.append(None)
        return out


def picture(rng: np.random.Generator, h: int, w: int, texture: str) -> np.ndarray:
    """noise: every pixel random (JPEG's worst case); smooth: gradients and a few shapes (photo-like)."""
    if texture == "noise":
        return rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
    yy, xx = np.mgrid[0:h, 0:w]
    base = np.stack([(xx * 255 // w), (yy * 255 // h), ((xx + yy) * 127 // (w + h))], axis=-1).astype(np.uint8)
    for _ in range(6):
        c = tuple(int(v) for v in rng.integers(0, 255, 3))
        cv2.circle(base, (int(rng.integers(0, w)), int(rng.integers(0, h))), int(rng.integers(10, h // 3)), c, -1)
    return cv2.GaussianBlur(base, (5, 5), 0)


def corpus(folder: Path, n: int, size: tuple[int, int], seed: int, texture: str) -> list[dict]:
    """n images, a 'mug' box at a random place in each; records after grounding."""
    rng = np.random.default_rng(seed)
    h, w = size
    rows = []
    for i in range(n):
        img = picture(rng, h, w, texture)
        bw, bh = int(rng.integers(w // 4, w // 2)), int(rng.integers(h // 4, h // 2))
        x0, y0 = int(rng.integers(0, w - bw)), int(rng.integers(0, h - bh))
        path = folder / f"img{i:05d}.png"
        cv2.imwrite(str(path), img)
        rec = new_record({"item_id": f"item{i}", "rgb_path": str(path), "objects": ["mug"]}, "grasp")
        box = [float(x0), float(y0), float(x0 + bw), float(y0 + bh)]
        rec.update(object_label="mug", object_box=box, object_score=0.9,
                   detections=[{"label": "mug", "score": 0.9, "box": box}])
        rows.append(rec)
    return rows


def run_stage(base_url: str, rows: list[dict], vision: bool, side: int) -> tuple[float, int]:
    """Seconds for the segment stage over `rows` (the part prompt asked per distinct question)."""
    g = GROUNDERS.create("openai:bench", base_url=base_url, store="none", vision=vision, vision_max_side=side,
                         max_concurrency=8)
    stage = SegmentStage(BoxSegmenter({("mug", "handle")}), g, max_reprompts=0)
    stage.setup()
    batch = [dict(r, stage_ms={}) for r in rows]
    start = time.perf_counter()
    for i in range(0, len(batch), 16):
        stage(batch[i:i + 16])
    seconds = time.perf_counter() - start
    requests = g.usage()["requests"]
    g.close()
    assert all(r["part"] == "handle" for r in batch), "every record should get its part"
    return seconds, requests


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--records", type=int, default=200)
    ap.add_argument("--side", type=int, default=448, help="vision_max_side")
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--texture", choices=("smooth", "noise"), default="smooth")
    ap.add_argument("--repeat", type=int, default=3, help="runs of each path (the fastest is reported)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        rows = corpus(Path(tmp), args.records, (args.height, args.width), args.seed, args.texture)
        # the crop alone: cut, scale, JPEG-encode (image already decoded, as in the stage)
        images = [load_rgb(r["rgb_path"]) for r in rows]
        times, sizes = [], []
        for img, r in zip(images, rows, strict=True):
            t0 = time.perf_counter()
            crop = crop_object(img, r["object_box"], args.side)
            times.append(time.perf_counter() - t0)
            sizes.append(len(crop.jpeg))
        brain = PaperBrain(TABLE)
        with LLMServer(brain) as srv:
            run_stage(srv.base_url, rows, False, args.side)  # warm-up: images decoded (and cached) once
            text_runs, vision_runs = [], []
            for _ in range(args.repeat):  # alternated, so that load on the machine hits both alike
                text_runs.append(run_stage(srv.base_url, rows, False, args.side))
                vision_runs.append(run_stage(srv.base_url, rows, True, args.side))
            text_s, text_req = min(text_runs)
            vision_s, vision_req = min(vision_runs)
            text_body = next(len(json.dumps(b)) for b in srv.requests if isinstance(b["messages"][0]["content"], str))
            vision_bodies = [len(json.dumps(b)) for b in srv.requests if isinstance(b["messages"][0]["content"], list)]
    n = args.records
    print(f"{n} records, {args.width}x{args.height} {args.texture} images, vision_max_side {args.side}, "
          "loopback server")
    print(f"crop + JPEG encode: median {statistics.median(times) * 1e3:.2f} ms per record "
          f"(p90 {sorted(times)[int(0.9 * n)] * 1e3:.2f} ms); JPEG median {statistics.median(sizes) / 1024:.1f} KiB")
    print(f"request body: text {text_body} bytes; vision median {statistics.median(vision_bodies) / 1024:.1f} KiB "
          f"({statistics.median(vision_bodies) / text_body:.0f}x)")
    print(f"requests: text {text_req} for {n} records; vision {vision_req}")
    print(f"segment stage (part prompt + segmentation): text {text_s / n * 1e3:.2f} ms per record, "
          f"vision {vision_s / n * 1e3:.2f} ms per record ({vision_s / text_s:.1f}x)")
    print(f"vision overhead per record: {(vision_s - text_s) / n * 1e3:.2f} ms, "
          f"+{(statistics.median(vision_bodies) - text_body) / 1024:.1f} KiB sent")


if __name__ == "__main__":
    main()
