"""Does a VLM backend run slower inside a Ray actor, or only while Ray runs beside it?

`bench_vlm_stages.py` finds some backends slower inside `oval label` than bare. This separates the two
causes on one real-size model (built as that bench builds it, random weights) and the same decoded images:
the backend's own `detect`, timed (wall and CPU seconds, cold then warm) in a plain process before Ray
starts; then, alternating (--rounds), in a Ray task on the local Ray (workers at normal priority) and in
the same plain process with Ray's processes running beside it. If the plain process is then as slow as the
Ray task, the time is lost to the machine being shared (CPU time per operation goes up), not to the actor
or the pipeline around the model.

    .venv/bin/python tools/bench/bench_model_beside_ray.py --backend grounding-dino --images 2 --threads 1
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import pipeline  # noqa: F401  (the loopback settings, before anything imports ray)
from manifests.io import read_manifest
from tools.bench.bench_vlm_stages import build_in_subprocess, synth_corpus

DETECTORS_ = ("owlv2", "grounding-dino")


def timed_passes(spec: str, backend: str, rows: list[dict[str, Any]], threads: int, tag: str) -> list[dict]:
    """Cold and warm passes of the backend over the rows' images: wall, CPU and the backend's own phases."""
    import torch

    from stages.detect.base import DETECTORS, DetectRequest
    from storage.datafiles import load_rgb

    torch.set_num_threads(threads)
    if backend not in DETECTORS_:
        raise SystemExit(f"error: {backend}: only detectors ({', '.join(DETECTORS_)}) for now")
    det = DETECTORS.create(spec, batch_size=4, device="cpu")
    det.setup()
    requests = [DetectRequest(image=load_rgb(r["rgb_path"]), names=list(r["objects"]), row=r) for r in rows]
    out = []
    for label in ("cold", "warm"):
        det.timings.clear()
        wall, cpu = time.perf_counter(), time.process_time()
        det.detect(requests)
        out.append({"where": tag, "pass": label, "wall_s": round(time.perf_counter() - wall, 2),
                    "cpu_s": round(time.process_time() - cpu, 2),
                    "forward_s": round(det.timings["forward"] / 1000, 2)})
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--backend", default="grounding-dino", choices=DETECTORS_)
    ap.add_argument("--images", type=int, default=2)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (the Ray task reserves as many CPUs)")
    ap.add_argument("--rounds", type=int, default=2, help="Ray task / plain pairs after Ray starts")
    args = ap.parse_args()
    os.environ["OMP_NUM_THREADS"] = str(args.threads)
    work = Path(tempfile.mkdtemp(prefix="oval-beside-ray-"))
    rows = read_manifest(synth_corpus(work, args.images, 0)).to_pylist()
    spec = f"{args.backend}:{build_in_subprocess(args.backend, work / 'models')}"
    results = timed_passes(spec, args.backend, rows, args.threads, "plain, before Ray")

    from pipeline.ray_runtime import connect, run_in_worker

    os.environ["RAY_worker_niceness"] = "0"  # Ray starts workers at nice 15; this process runs at 0
    connect("", os.cpu_count())
    for _ in range(args.rounds):  # interleaved: the machine's load drifts under both
        results += run_in_worker(timed_passes, spec, args.backend, rows, args.threads, "Ray task",
                                 num_cpus=args.threads)
        results += timed_passes(spec, args.backend, rows, args.threads, "plain, Ray running beside")
    print(f"{'where':28s} {'pass':5s} {'wall s':>7s} {'CPU s':>7s} {'forward s':>9s}")
    for r in results:
        print(f"{r['where']:28s} {r['pass']:5s} {r['wall_s']:7.2f} {r['cpu_s']:7.2f} {r['forward_s']:9.2f}")
    base = min(r["cpu_s"] for r in results if r["where"] == "plain, before Ray")
    for where in ("Ray task", "plain, Ray running beside"):
        best = min(r["cpu_s"] for r in results if r["where"] == where)
        print(f"{where}: best CPU s / plain before Ray = {best / base:.2f}")


if __name__ == "__main__":
    main()
