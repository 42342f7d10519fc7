"""The pipeline's own per-item work without Ray: the gt stage actor's loop in this process against the bare
work, one batch of each in turn.

`oval label`'s share of the bare work (tools/bench/bench_pipeline.py) is the product of two factors: what the
stage actor's loop costs an item against the bare loop (what a record holds beyond the issue's bare list, and
the bookkeeping of rows, stages and shards), and what Ray and Ray Data add (their processes, the start, the
hand-offs). This bench measures the first alone: one process, one thread, CPU time, the same items, the same
functions, batch by batch in turn (bare, bare + record, the actor), so that the machine's noise falls on all
three alike.

    MALLOC_ARENA_MAX=1 MALLOC_MMAP_THRESHOLD_=33554432 MALLOC_TRIM_THRESHOLD_=268435456 \
        .venv/bin/python -m tools.bench.bench_stage_loop --items 1920 --repeat 2

(the malloc settings are those of the run's workers, pipeline/ray_runtime.py:WORKER_MALLOC_ENV; glibc reads
them at the process's start, so they go on the command line.)
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path

from manifests.io import read_manifest
from pipeline.actors import StageActor
from pipeline.build import build_stage, stage_names
from pipeline.config import load_config
from storage.run_folder import open_staging
from tools.bench.bench_pipeline import _bare_items, replicated_manifest
from tools.synth.umd import synth_umd


def cpu_seconds(fn: Callable[[], object]) -> float:
    start = time.process_time()
    fn()
    return time.process_time() - start


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--items", type=int, default=1920)
    ap.add_argument("--frames", type=int, default=160, help="distinct synthesized frames (a batch repeats none)")
    ap.add_argument("--batch", type=int, default=64, help="items a batch (the gt detector's batch size)")
    ap.add_argument("--repeat", type=int, default=2)
    args = ap.parse_args()

    import cv2

    cv2.setNumThreads(1)  # a one-CPU stage actor's OpenCV threads (pipeline/actors.py)
    with tempfile.TemporaryDirectory(prefix="bench-stage-loop-") as tmp:
        tmp = Path(tmp)
        synth_umd(tmp / "umd", args.frames, 0)
        table = read_manifest(replicated_manifest(tmp / "umd", args.items, tmp / "m.parquet"))
        rows = table.to_pylist()
        config = load_config(overrides={"detector": {"backend": "gt"}, "segmenter": {"backend": "gt"},
                                        "grounding": {"backend": "table:builtin"}, "grasp": {"backend": "none"}})
        out = tmp / "out"
        out.mkdir()
        names = stage_names(config)
        actor = StageActor([partial(build_stage, n, config, out, None) for n in names], str(open_staging(out)),
                           args.batch)
        spent = {"bare": 0.0, "bare_records": 0.0, "stage_actor": 0.0}
        for _ in range(args.repeat):
            for start in range(0, args.items, args.batch):
                chunk, batch = rows[start:start + args.batch], table.slice(start, args.batch)
                spent["bare"] += cpu_seconds(lambda c=chunk: _bare_items(c, "none"))
                spent["bare_records"] += cpu_seconds(lambda c=chunk: _bare_items(c, "none", records=True))
                spent["stage_actor"] += cpu_seconds(lambda b=batch: actor.process(b))
        done = args.items * args.repeat
        ms = {k: round(1000 * v / done, 3) for k, v in spent.items()}
        print(json.dumps({"stages": names, "items": done, "ms_per_item": ms}))
        print(f"bare / stage actor: {spent['bare'] / spent['stage_actor']:.3f}   "
              f"bare + record / stage actor: {spent['bare_records'] / spent['stage_actor']:.3f}")


if __name__ == "__main__":
    main()
