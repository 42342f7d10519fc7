"""Benchmark `oval synth umd`: seconds per frame, serial vs process workers, and where the time goes.

    .venv/bin/python -m tools.bench.bench_synth --frames 34 --workers 2

Prints wall seconds per frame for workers=1 and workers=N measured side by side in one run (and checks
that both wrote the same bytes), a per-stage split of the serial path (scene, ray-cast render, encode and
write), and the MAT writer against scipy's savemat on the same label maps.
"""

from __future__ import annotations

import argparse
import io
import os
import tempfile
import time
from pathlib import Path

import numpy as np


def _files(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=34)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    from scipy.io import savemat

    from tools.synth.umd import plan, render_job, resolve_categories, synth_umd
    from tools.synth.writer import frame_paths, mat_bytes, rank_from_label, write_frame

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        synth_umd(tmp / "warm", 2, args.seed)  # imports, caches
        t0, c0 = time.perf_counter(), time.process_time()
        synth_umd(tmp / "w1", args.frames, args.seed, workers=1)
        t1, c1 = time.perf_counter(), time.process_time()
        synth_umd(tmp / f"w{args.workers}", args.frames, args.seed, workers=args.workers)
        t2 = time.perf_counter()
        s1, sn = (t1 - t0) / args.frames, (t2 - t1) / args.frames
        same = _files(tmp / "w1") == _files(tmp / f"w{args.workers}")
        print(f"frames={args.frames}  workers=1: {s1:.3f} s/frame (CPU {(c1 - c0) / args.frames:.3f} s, all threads)"
              f"   workers={args.workers}: {sn:.3f} s/frame   speed-up {s1 / sn:.2f}x   identical files: {same}")
        print(f"load average now: {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs (wall times stretch under load)")

        # where the serial time goes
        jobs = plan(args.frames, resolve_categories(None))
        t_render = t_write = 0.0
        labels = []
        for job in jobs:
            a = time.perf_counter()
            frame, _ = render_job(args.seed, job)
            b = time.perf_counter()
            write_frame(frame_paths(tmp / "split", job.tool_dir, job.frame), frame.rgb, frame.depth_mm, frame.label)
            c = time.perf_counter()
            t_render += b - a
            t_write += c - b
            labels.append(frame.label)
        n = len(jobs)
        print(f"serial split per frame: scene+render {t_render / n:.3f} s, encode+write {t_write / n:.3f} s")

        # MAT writing: ours (zlib level 1, fixed header) vs scipy.io.savemat (default level)
        def ours(lab):
            return mat_bytes({"gt_label": lab}) + mat_bytes({"gt_label": rank_from_label(lab)})

        def scipy_mat(lab):
            out = []
            for arr in (lab, rank_from_label(lab)):
                buf = io.BytesIO()
                savemat(buf, {"gt_label": arr}, do_compression=True)
                out.append(buf.getvalue())
            return b"".join(out)

        for fn in (ours, scipy_mat):  # warm
            fn(labels[0])
        a = time.perf_counter()
        size_ours = sum(len(ours(lab)) for lab in labels)
        b = time.perf_counter()
        size_scipy = sum(len(scipy_mat(lab)) for lab in labels)
        c = time.perf_counter()
        ours_ms, scipy_ms = (b - a) / n * 1000, (c - b) / n * 1000
        print(f"label.mat + label_rank.mat per frame: ours {ours_ms:.1f} ms ({size_ours / n / 1024:.0f} KiB), "
              f"scipy savemat {scipy_ms:.1f} ms ({size_scipy / n / 1024:.0f} KiB), ratio {scipy_ms / ours_ms:.2f}x")
        print(f"mean tool pixels per frame: {np.mean([(lab > 0).sum() for lab in labels]):.0f}")


if __name__ == "__main__":
    main()
