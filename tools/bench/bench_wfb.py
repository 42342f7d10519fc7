"""Weighted F-measure speed: tools.score.wfb against a straightforward scipy port, side by side.

The port is what the common Python WFb does: distance_transform_edt with indices over the full frame and a
2-D ndimage.convolve of the 7x7 kernel. Both run on the same synthesized 640x480 label maps in one process;
the script checks that every value agrees to 1e-9, then prints ms per image and the ratio. Then it scores
a whole synthesized corpus (default 28,800 frames, the size of UMD) through the parallel corpus scorer
on all cores, with label maps synthesized in the workers (no files), and prints the wall time.

    .venv/bin/python tools/bench/bench_wfb.py [--frames 28800] [--images 60] [--workers 0]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

import cv2
import numpy as np
from scipy import ndimage

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from schemas.vocab import UMD_AFFORDANCES, UMD_CATEGORIES  # noqa: E402
from tools.score import umd  # noqa: E402
from tools.score.wfb import EPS, fspecial_gaussian, wfb  # noqa: E402

H, W = 480, 640


def wfb_scipy_port(fg: np.ndarray, gt: np.ndarray) -> float:
    """The usual Python port of WFb.m, full frame."""
    e = np.abs(fg - gt)
    dst, idxt = ndimage.distance_transform_edt(~gt, return_indices=True)
    et = e.copy()
    out = ~gt
    et[out] = e[idxt[0][out], idxt[1][out]]
    ea = ndimage.convolve(et, fspecial_gaussian(), mode="constant", cval=0.0)
    min_e_ea = np.where(gt & (ea < e), ea, e)
    b = np.where(gt, 1.0, 2.0 - np.exp(np.log(0.5) / 5.0 * dst))
    ew = min_e_ea * b
    tpw = gt.sum() - ew[gt].sum()
    fpw = ew[out].sum()
    r = 1.0 - ew[gt].mean()
    p = tpw / (EPS + tpw + fpw)
    return float(2.0 * r * p / (EPS + r + p))


def synth_frame(seed: int) -> np.ndarray:
    """A UMD-like label map: one tool (two or three affordance parts) somewhere on a 640x480 frame."""
    rng = np.random.default_rng(seed)
    cat = list(UMD_CATEGORIES)[seed % len(UMD_CATEGORIES)]
    ids = UMD_CATEGORIES[cat]
    gt = np.zeros((H, W), np.uint8)
    cx, cy = int(rng.integers(160, 480)), int(rng.integers(130, 350))
    angle = float(rng.uniform(0, 180))
    length = int(rng.integers(90, 200))
    for k, aff in enumerate(ids):  # parts laid along the tool's axis, last ones drawn over the first
        off = (k - (len(ids) - 1) / 2) * length * 0.5
        px = int(cx + off * np.cos(np.radians(angle)))
        py = int(cy + off * np.sin(np.radians(angle)))
        axes = (int(length * rng.uniform(0.25, 0.45)), int(rng.integers(12, 45)))
        cv2.ellipse(gt, (px, py), axes, angle, 0, 360, int(aff), -1)
    return gt


def synth_prediction(gt: np.ndarray, aff: int, seed: int) -> np.ndarray:
    """A plausible prediction for one affordance: the part shifted, grown or shrunk, plus a spurious blob."""
    rng = np.random.default_rng(seed + 7919 * aff)
    m = (gt == aff).astype(np.uint8)
    m = np.roll(m, (int(rng.integers(-8, 9)), int(rng.integers(-8, 9))), (0, 1))
    k = int(rng.integers(0, 4))
    if k:
        m = (cv2.dilate if rng.random() < 0.5 else cv2.erode)(m, np.ones((2 * k + 1, 2 * k + 1), np.uint8))
    if rng.random() < 0.3:
        cv2.circle(m, (int(rng.integers(0, W)), int(rng.integers(0, H))), int(rng.integers(5, 25)), 1, -1)
    return m.astype(np.float64)


def cases(n: int, offset: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    out = []
    for i in range(n):
        gt = synth_frame(offset + i)
        for aff in np.flatnonzero(np.bincount(gt.ravel(), minlength=8)[1:]) + 1:
            out.append((synth_prediction(gt, int(aff), offset + i), gt == aff))
    return out


def full_frame_cases(n: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """Worst case for the crop: GT and prediction spread over the whole frame."""
    out = []
    rng = np.random.default_rng(99)
    for _ in range(n):
        gt = np.zeros((H, W), bool)
        gt[int(rng.integers(0, 40)) : H - int(rng.integers(0, 40)), int(rng.integers(0, 40)) : W - 20] = True
        gt[100:200, 200:300] = False
        fg = np.roll(gt, (5, -7), (0, 1)).astype(np.float64)
        fg[rng.random((H, W)) < 0.01] = 1.0
        out.append((fg, gt))
    return out


def timed(fn, data) -> tuple[list[float], float, float]:
    """Values, then wall and CPU ms per pair (CPU time is the steadier one on a shared machine)."""
    t, c = time.perf_counter(), time.process_time()
    vals = [fn(fg, gt) for fg, gt in data]
    n = len(data)
    return vals, (time.perf_counter() - t) / n * 1e3, (time.process_time() - c) / n * 1e3


def side_by_side(name: str, data: list[tuple[np.ndarray, np.ndarray]], repeats: int = 3) -> None:
    best = {"fast": [float("inf")] * 2, "port": [float("inf")] * 2}
    for _ in range(repeats):  # alternate, keep the best of each: the same machine state for both
        fast, *t_fast = timed(wfb, data)
        port, *t_port = timed(wfb_scipy_port, data)
        best["fast"] = [min(x, y) for x, y in zip(best["fast"], t_fast, strict=True)]
        best["port"] = [min(x, y) for x, y in zip(best["port"], t_port, strict=True)]
    diff = max(abs(a - b) for a, b in zip(fast, port, strict=True))
    status = "OK" if diff <= 1e-9 else "MISMATCH"
    (pw, pc), (fw, fc) = best["port"], best["fast"]
    print(f"{name}: {len(data)} (image, affordance) pairs, 640x480")
    print(f"  scipy port      {pw:8.2f} ms per pair wall {pc:8.2f} ms CPU")
    print(f"  tools.score.wfb {fw:8.2f} ms per pair wall {fc:8.2f} ms CPU")
    print(
        f"  speed-up        {pw / fw:8.2f}x wall       {pc / fc:8.2f}x CPU   max |diff| {diff:.2e} ({status} at 1e-9)"
    )
    if diff > 1e-9:
        raise SystemExit(1)


def _corpus_chunk(seeds: range) -> tuple[int, float, float, float]:
    """Synthesize and score frames `seeds` (as the corpus scorer's umd.score_image does per image).

    Returns (pairs scored, sum of scores, CPU s synthesizing, CPU s scoring): CPU time, not wall time,
    so that the split stays meaningful on a machine shared with other jobs.
    """
    cv2.setNumThreads(1)
    n, total, synth_cpu, score_cpu = 0, 0.0, 0.0, 0.0
    for s in seeds:
        t = time.process_time()
        gt = synth_frame(s)
        affs = [int(a) for a in np.flatnonzero(np.bincount(gt.ravel(), minlength=8)[1:]) + 1]
        preds = {UMD_AFFORDANCES[a]: synth_prediction(gt, a, s) for a in affs}
        t2 = time.process_time()
        for v in umd.score_image(preds, gt, "full").values():
            if v is not None:
                n += 1
                total += v
        t3 = time.process_time()
        synth_cpu += t2 - t
        score_cpu += t3 - t2
    return n, total, synth_cpu, score_cpu


def corpus(frames: int, workers: int, chunk: int = 200) -> None:
    chunks = [range(i, min(i + chunk, frames)) for i in range(0, frames, chunk)]
    load0 = os.getloadavg()[0]
    t = time.perf_counter()
    with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn")) as pool:
        parts = list(pool.map(_corpus_chunk, chunks))
    wall = time.perf_counter() - t
    n = sum(p[0] for p in parts)
    synth, score = sum(p[2] for p in parts), sum(p[3] for p in parts)
    print(f"corpus: {frames} synthesized 640x480 frames, {n} (image, affordance) pairs, {workers} processes")
    print(
        f"  wall {wall:.1f} s ({wall / frames * 1e3:.2f} ms per frame; load average {load0:.1f} -> "
        f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores), mean WFb {sum(p[1] for p in parts) / n:.3f}"
    )
    print(
        f"  CPU: scoring {score:.1f} s ({score / n * 1e3:.2f} ms per pair, {score / frames * 1e3:.2f} ms per frame), "
        f"synthesizing maps {synth:.1f} s; scoring alone on {workers} free cores: ~{score / workers:.1f} s wall"
    )


def label_read_ms(n: int = 200) -> float:
    """ms to read one 640x480 label.mat (MATLAB-style compressed) through storage.datafiles.load_label."""
    import tempfile

    from scipy.io import savemat

    from storage.datafiles import load_label

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "frame_label.mat"
        savemat(path, {"gt_label": synth_frame(0)}, do_compression=True)
        t = time.perf_counter()
        for _ in range(n):
            load_label(str(path))
        return (time.perf_counter() - t) / n * 1e3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--images", type=int, default=60, help="frames for the side-by-side timing")
    ap.add_argument("--frames", type=int, default=28800, help="frames for the whole-corpus run (0 = skip)")
    ap.add_argument("--workers", type=int, default=0, help="processes for the corpus run (0 = all cores)")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    print(f"cores: {os.cpu_count()}")
    side_by_side("UMD-like frames (one tool per frame)", cases(args.images))
    side_by_side("worst case (GT and prediction span the frame)", full_frame_cases(max(args.images // 4, 5)))
    if args.frames:
        workers = args.workers or os.cpu_count() or 1
        corpus(args.frames, workers)
        ms = label_read_ms()
        print(
            f"  + reading label.mat: {ms:.2f} ms per frame -> ~{ms * args.frames / 1e3 / workers:.1f} s more "
            f"for the corpus on {workers} processes"
        )


if __name__ == "__main__":
    main()
