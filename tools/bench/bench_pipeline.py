"""Throughput and memory of `oval label` with the offline backends, at several corpus sizes, against the
bare per-item work.

Each size runs `oval label` in a fresh subprocess (its own local Ray) while this script samples the
resident memory of the whole process tree (driver + Ray workers) and of the driver alone. The
manifest reuses a set of synthesized frames (more than a batch holds) under distinct item ids, so the
per-item work is real and the corpus size is what varies.

Around each size, the same items' bare work runs with no Ray and no pipeline, in `--workers` plain
processes on the same cores, with the stage actors' OpenCV threads (one each), their malloc settings
(pipeline/ray_runtime.py:WORKER_MALLOC_ENV) and at the same priority as `oval label`'s workers: decode the
rgb and label, check the depth header (decode the depth too when grasps are on), the gt box and masks,
their RLE, and the grasp planner when it is on. `oval label`'s items/s is reported as a share of that (the
physical limit of this machine for this work: the faster of a measure just before and one just after
`oval label`), and as a share of the same work plus what else a record holds that costs compute (the
object mask and its RLE, the quality signals and score: stages/segment, stages/quality), which `oval
label` also does.

    .venv/bin/python tools/bench/bench_pipeline.py --sizes 2000 20000 --workers 2
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import psutil
import pyarrow as pa

from manifests.io import write_manifest
from manifests.umd import build_umd_manifest
from pipeline.ray_runtime import worker_env
from tools.synth.umd import synth_umd


def replicated_manifest(root: Path, n: int, path: Path) -> Path:
    base = build_umd_manifest(root).to_pylist()
    rows = []
    for i in range(n):
        row = dict(base[i % len(base)])
        row["item_id"] = f"{row['item_id']}#{i:06d}"
        rows.append(row)
    return write_manifest(pa.Table.from_pylist(rows, schema=pa.schema(build_umd_manifest(root).schema)), path)


class TreeMemory:
    """Peak RSS of a process and all its descendants, sampled every `period` seconds."""

    def __init__(self, pid: int, period: float = 0.2):
        self.proc = psutil.Process(pid)
        self.period = period
        self.peak_tree = 0
        self.peak_driver = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                procs = [self.proc, *self.proc.children(recursive=True)]
                rss = 0
                for p in procs:
                    try:
                        rss += p.memory_info().rss
                    except psutil.Error:
                        pass
                self.peak_tree = max(self.peak_tree, rss)
                self.peak_driver = max(self.peak_driver, self.proc.memory_info().rss)
            except psutil.Error:
                pass
            time.sleep(self.period)

    def __enter__(self) -> TreeMemory:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()


def run_once(manifest: Path, out: Path, workers: int, grasp: str) -> dict:
    cmd = [sys.executable, "-m", "tools.cli", "label", str(manifest), "-o", str(out), "--detector", "gt",
           "--segmenter", "gt", "--grounding", "table:builtin", "--grasp", grasp, "--workers", str(workers),
           "--no-progress"]
    start = time.perf_counter()
    # Ray starts its workers at nice 15; the bare processes run at the priority they were started with: both
    # at normal priority, or on a shared machine the other users' processes decide the ratio.
    env = {**os.environ, "RAY_worker_niceness": "0"}
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    with TreeMemory(proc.pid) as mem:
        stdout, stderr = proc.communicate()
    wall = time.perf_counter() - start
    if proc.returncode not in (0, 1):
        raise SystemExit(f"oval label failed ({proc.returncode}):\n{stderr[-3000:]}")
    run = json.loads((out / "run.json").read_text())
    stage_s = sum(v["total_s"] for v in run["records"]["stage_time"].values())
    return {
        "items": run["this_run"]["items_processed"],
        "records": run["this_run"]["records_written"],
        "items_per_s": run["this_run"]["items_per_s"],
        "pipeline_s": run["this_run"]["wall_s"],
        "ray_startup_s": run["ray_startup_s"],
        "process_wall_s": round(wall, 2),
        "peak_tree_mib": round(mem.peak_tree / 2**20, 1),
        "peak_driver_mib": round(mem.peak_driver / 2**20, 1),
        "by_status": run["records"]["by_status"],
        "stage_mean_ms": {k: v["mean_ms"] for k, v in run["records"]["stage_time"].items()},
        # The stages' own time (the records' stage_ms) against the actors' share of the run's wall: what is
        # left is Ray's and the actor adapter's (batches to rows and back, the shard written, the hand-offs).
        "stage_s": round(stage_s, 2),
        "stage_share_of_workers_wall": round(stage_s / (workers * run["this_run"]["wall_s"]), 3),
    }


def _bare_items(rows: list[dict], grasp: str, records: bool = False) -> int:
    """The per-item work of the gt pipeline, in plain Python (one process's share of the items). With
    `records`, also what else a record holds that costs compute: the object mask and its RLE, and the
    quality signals and score of each part mask."""
    from schemas.rle import encode_mask, pixel_bounds
    from schemas.vocab import UMD_AFFORDANCE_IDS
    from stages.quality.score import QualityThresholds, quality, read_signals, rle_window
    from stages.segment.base import cleared_outside
    from storage.datafiles import check_depth, clear_cache, load_depth, load_label, load_rgb

    thresholds = QualityThresholds()

    planner = None
    if grasp != "none":
        from stages.grasp.base import GRASP_PLANNERS, GraspRequest

        planner = GRASP_PLANNERS.create(grasp)
        planner.setup()
    for row in rows:
        clear_cache()  # each item decoded (the pipeline empties its cache every batch; no batch repeats a frame)
        rgb = load_rgb(row["rgb_path"])
        shape = rgb.shape[:2]
        label = load_label(row["label_path"], shape)
        depth = load_depth(row["depth_path"], shape) if planner else check_depth(row["depth_path"], shape)
        box = pixel_bounds(label > 0)  # the gt detector's box
        if records:
            obj = cleared_outside(label > 0, box)
            obj_rle = encode_mask(obj)
        for task in row["tasks"]:
            mask = cleared_outside(label == UMD_AFFORDANCE_IDS[task], box)
            rle = encode_mask(mask)
            if records:
                signals = read_signals(mask, obj, box, detection_score=1.0, mask_score=1.0,
                                       window=rle_window([rle, obj_rle]))
                quality(signals, thresholds)
            if planner is not None:
                planner.plan(GraspRequest(depth, mask, tuple(row["intrinsics"]), row))
    return len(rows)


def _bare_process() -> None:
    """A bare process, before the clock: the modules of the work imported, and OpenCV's threads as a one-CPU
    stage actor's (pipeline/actors.py:opencv_threads_as_omp). Spawned, not forked: a fork of this process,
    whose OpenCV pool has run (the synthesized frames), would hang setting it."""
    import cv2

    import schemas.rle  # noqa: F401
    import stages.grasp.base  # noqa: F401
    import stages.quality.score  # noqa: F401
    import stages.segment.base  # noqa: F401
    import storage.datafiles  # noqa: F401

    cv2.setNumThreads(1)


def bare_items_per_s(manifest: Path, n: int, workers: int, grasp: str, records: bool = False) -> float:
    """Items/s of the bare per-item work over the manifest's first `n` items in `workers` processes."""
    import multiprocessing as mp

    from manifests.io import read_manifest

    rows = read_manifest(manifest).slice(0, n).to_pylist()
    chunks = [rows[i::workers] for i in range(workers)]
    with mp.get_context("spawn").Pool(workers, initializer=_bare_process) as pool:
        pool.map(abs, range(workers))  # the processes are up before the clock starts
        start = time.perf_counter()
        done = sum(pool.starmap(_bare_items, [(c, grasp, records) for c in chunks]))
        wall = time.perf_counter() - start
    return done / wall


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[200, 2000])
    ap.add_argument("--frames", type=int, default=160,
                    help="distinct synthesized frames behind the items (more than a batch's 64: no batch decodes "
                         "a frame twice)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--grasp", default="none", help="grasp backend (none = detect, ground, segment only)")
    ap.add_argument("--bare-items", type=int, default=4000, help="items the bare measure runs per size (at most)")
    args = ap.parse_args()
    # The bare processes (spawned) and `oval label` (whose Ray workers get them anyway) allocate with the malloc
    # settings of the run's workers: the two sides differ in Ray and the pipeline, not in the allocator.
    os.environ.update(worker_env())
    with tempfile.TemporaryDirectory(prefix="bench-pipeline-") as tmp:
        tmp = Path(tmp)
        synth_umd(tmp / "umd", args.frames, 0)
        results = {}
        for n in args.sizes:
            manifest = replicated_manifest(tmp / "umd", n, tmp / f"m{n}.parquet")
            m = min(n, args.bare_items)
            # The bare work is measured just before and just after `oval label`, and the faster of the two is
            # the limit: on a shared machine a single short measure swings by 15 % or more.
            bare = [bare_items_per_s(manifest, m, args.workers, args.grasp)]
            full = [bare_items_per_s(manifest, m, args.workers, args.grasp, records=True)]
            load_before = psutil.getloadavg()[0]
            results[n] = run_once(manifest, tmp / f"out{n}", args.workers, args.grasp)
            load_after = psutil.getloadavg()[0]
            bare.append(bare_items_per_s(manifest, m, args.workers, args.grasp))
            full.append(bare_items_per_s(manifest, m, args.workers, args.grasp, records=True))
            results[n]["bare_items_per_s"] = round(max(bare), 1)
            results[n]["share_of_bare"] = round(results[n]["items_per_s"] / max(bare), 3)
            results[n]["bare_records_items_per_s"] = round(max(full), 1)
            results[n]["share_of_bare_records"] = round(results[n]["items_per_s"] / max(full), 3)
            results[n]["bare_measures"] = [round(b, 1) for b in (*bare, *full)]
            results[n]["load_avg_1min"] = [round(load_before, 1), round(load_after, 1)]
            print(json.dumps({"size": n, **results[n]}), flush=True)
    small, large = results[min(results)], results[max(results)]

    def row(key: str, fmt: str) -> str:
        return " / ".join(f"{n}: {format(r[key], fmt)}" for n, r in results.items())

    print(f"\nitems/s: {row('items_per_s', '.1f')}")
    print(f"bare per-item work, items/s (no Ray, {args.workers} processes): {row('bare_items_per_s', '.1f')}")
    print(f"oval label as a share of bare: {row('share_of_bare', '.2f')}")
    print(f"bare with the records' object mask and quality score, items/s: {row('bare_records_items_per_s', '.1f')}")
    print(f"oval label as a share of that: {row('share_of_bare_records', '.2f')}")
    print("1-minute load average before / after each size's oval label: "
          + " / ".join(f"{n}: {r['load_avg_1min']}" for n, r in results.items()))
    print(f"Ray start-up (s): {row('ray_startup_s', '.1f')}")
    print(f"the stages' own time (records' stage_ms) as a share of {args.workers} workers x the run's wall: "
          f"{row('stage_share_of_workers_wall', '.2f')}")
    for key, what in (("peak_tree_mib", "process tree"), ("peak_driver_mib", "driver")):
        print(f"peak memory, {what} (MiB): {row(key, '.0f')}  (largest / smallest = {large[key] / small[key]:.2f})")

if __name__ == "__main__":
    main()
