"""Audit and COCO export speed on a large synthesized run, beside a small one, in one process.

Writes two runs of hand-built records (640x480 images, real RLE masks, 5 grasps each): a small one and a
large one (default 400 and 30,000 records), then times on each: the summary (all records), a report with
--sample 200 (summary + sampling + 200 overlays + HTML), and the COCO export of every record. Prints
seconds and the large/small ratio: a sampled report should cost about the same whatever the run's size.

    .venv/bin/python tools/bench/bench_audit.py [--small 400] [--large 30000] [--sample 200]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from schemas.record import new_record, records_table  # noqa: E402
from schemas.rle import encode_mask  # noqa: E402
from storage.run_folder import read_records  # noqa: E402
from tools.audit import build_report  # noqa: E402
from tools.audit.summary import summarize  # noqa: E402
from tools.export.coco import export_coco  # noqa: E402

H, W = 480, 640
TASKS = ("grasp", "contain")


def _assets(folder: Path, n_images: int) -> list[tuple[str, dict, list[float]]]:
    rng = np.random.default_rng(0)
    out = []
    for i in range(n_images):
        # A photo-like frame (smooth background, a few shapes, sensor noise): JPEG cost as for real images.
        yy, xx = np.mgrid[0:H, 0:W]
        img = np.dstack([(xx * 0.2 + 60), (yy * 0.3 + 50), (xx + yy) * 0.1 + 90]).astype(np.uint8)
        for _ in range(6):
            c = tuple(int(v) for v in rng.integers(0, 255, 3))
            cv2.circle(img, tuple(int(v) for v in rng.integers(0, 640, 2)), int(rng.integers(10, 60)), c, -1)
        img = cv2.add(cv2.GaussianBlur(img, (5, 5), 1.5), rng.integers(0, 8, (H, W, 3), np.uint8))
        mask = np.zeros((H, W), np.uint8)
        x, y = int(rng.integers(100, 500)), int(rng.integers(100, 380))
        cv2.ellipse(mask, (x, y), (40, 25), float(rng.uniform(0, 180)), 0, 360, 1, -1)
        path = folder / f"img_{i:03d}.jpg"
        cv2.imwrite(str(path), img)
        out.append((str(path), encode_mask(mask > 0), [x - 45.0, y - 45.0, x + 45.0, y + 45.0]))
    return out


def write_run(out: Path, n_records: int, assets: list) -> None:
    (out / "records").mkdir(parents=True)
    rows = []
    for r in range(n_records):
        path, rle, box = assets[(r // 2) % len(assets)]
        cx, cy = (box[0] + box[2]) / 2, (box[1] + box[3]) / 2
        item = {"item_id": f"tools/x_{r // 2:06d}", "rgb_path": path, "image_width": W, "image_height": H}
        rec = new_record(item, TASKS[r % 2])
        grasps = [
            {"score": 0.9 - 0.1 * k, "center_px": [cx, cy], "angle": 0.3 * k, "width_px": 40.0, "width": 0.04}
            for k in range(5)
        ]
        rec.update(
            status="ok" if r % 7 else "no_part",
            object_label="mug",
            object_score=0.9,
            object_box=box,
            object_reason="it can",
            part="handle",
            parts_tried=["handle"],
            part_reasons=["because"],
            part_round=0,
            mask=rle,
            grasps=grasps,
            stage_ms={"detect": 10.0, "ground": 0.1, "segment": 30.0, "grasp": 90.0},
        )
        rows.append(rec)
    for k in range(0, n_records, 5000):
        pq.write_table(records_table(rows[k : k + 5000]), out / "records" / f"shard-{k // 5000}.parquet")


def _time(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--small", type=int, default=400)
    ap.add_argument("--large", type=int, default=30000)
    ap.add_argument("--sample", type=int, default=200)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        (root / "img").mkdir()
        assets = _assets(root / "img", 50)
        runs = {"small": args.small, "large": args.large}
        for name, n in runs.items():
            write_run(root / name, n, assets)
        res: dict[str, dict[str, float]] = {}
        for name in runs:
            out = root / name
            res[name] = {
                "summary (all records)": _time(lambda out=out: summarize(read_records(out))),
                f"report --sample {args.sample}": _time(
                    lambda out=out, name=name: build_report(
                        out, root / f"rep-{name}", args.sample, progress=False
                    )
                ),
                "coco export (all records)": _time(
                    lambda out=out, name=name: export_coco(out, root / f"{name}.json")
                ),
            }
        print(f"records: small {args.small}, large {args.large}; times in seconds")
        print(f"{'step':<28}{'small':>10}{'large':>10}{'large/small':>13}{'large ms/rec':>14}")
        for step in res["small"]:
            s, lg = res["small"][step], res["large"][step]
            per = 1000 * lg / args.large
            print(f"{step:<28}{s:>10.3f}{lg:>10.3f}{lg / s:>13.2f}{per:>14.3f}")


if __name__ == "__main__":
    main()
