"""A model's forward in the main thread against the same forward in a second thread of the same process,
with glibc's default malloc and with the settings `oval label` gives its Ray workers
(pipeline/ray_runtime.py:WORKER_MALLOC_ENV).

Ray Data runs a stage actor's batches in a thread of the worker, not in its main thread, and glibc gives
each thread that allocates a malloc arena of its own; a bare benchmark runs in a main thread. Each setting
runs in a fresh process (glibc reads them at start): a warm-up forward, then `--repeat` rounds of one forward
in the main thread and one in a thread started for it (a thread that has not allocated before, as a stage
actor's is when its first batches run). The model is SAM ViT-B's image encoder at 1024 px
(facebook/sam-vit-base's size, random weights: compute does not depend on their values).

    .venv/bin/python tools/bench/bench_malloc_arena.py --threads 1 --repeat 2
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from pipeline.ray_runtime import WORKER_MALLOC_ENV  # noqa: E402


def child(threads: int, repeat: int) -> None:
    """One process: prints a JSON line of the forward's seconds and minor page faults, by thread."""
    import torch
    from transformers import SamConfig, SamModel

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    model = SamModel(SamConfig()).eval()
    pixels = torch.randn(1, 3, 1024, 1024)

    def forward() -> tuple[float, int]:
        faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        start = time.perf_counter()
        with torch.inference_mode():
            model.get_image_embeddings(pixels)
        return time.perf_counter() - start, resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults

    def in_new_thread() -> tuple[float, int]:
        got: list[tuple[float, int]] = []
        worker = threading.Thread(target=lambda: got.append(forward()))
        worker.start()
        worker.join()
        return got[0]

    forward()  # warm-up, in the main thread (where the model was built)
    out: dict[str, list] = {"main": [], "thread": []}
    for _ in range(repeat):
        out["main"].append(forward())
        out["thread"].append(in_new_thread())
    print(json.dumps(out), flush=True)
    os._exit(0)  # at once: the normal exit after torch ran in a second thread aborted ("terminate called")


def run(env: dict[str, str], threads: int, repeat: int) -> dict[str, list]:
    code = ("import sys; from tools.bench.bench_malloc_arena import child; "
            "child(int(sys.argv[1]), int(sys.argv[2]))")
    proc = subprocess.run([sys.executable, "-c", code, str(threads), str(repeat)], cwd=ROOT, env=env,
                          capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"error: the child failed:\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=1, help="torch threads")
    ap.add_argument("--repeat", type=int, default=2, help="rounds of (main, second thread) per setting")
    args = ap.parse_args()
    base = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}
    base.update({"PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": str(args.threads)})
    settings = {"glibc default": base, "worker settings": {**base, **WORKER_MALLOC_ENV}}
    print(f"SAM ViT-B image encoder, 1024 px, {args.threads} torch thread(s), {os.cpu_count()} CPUs, "
          f"load average {os.getloadavg()[0]:.1f}", flush=True)
    best = {}
    for name, env in settings.items():  # alternated, so a change in the machine's load hits both
        got = run(env, args.threads, args.repeat)
        main_s = min(s for s, _ in got["main"])
        thread_s = min(s for s, _ in got["thread"])
        best[name] = (main_s, thread_s)
        faults = {k: max(f for _, f in v) for k, v in got.items()}
        print(f"  {name:16s} main {main_s:6.2f} s, second thread {thread_s:6.2f} s "
              f"(second / main {thread_s / main_s:.2f}); minor faults a forward: main {faults['main']}, "
              f"thread {faults['thread']}; every pass: main {[round(s, 2) for s, _ in got['main']]}, "
              f"thread {[round(s, 2) for s, _ in got['thread']]}", flush=True)
    default, worker = best["glibc default"], best["worker settings"]
    print(f"\nsecond thread / main thread: glibc default {default[1] / default[0]:.2f}, "
          f"worker settings {worker[1] / worker[0]:.2f}; second thread, worker settings / default "
          f"{worker[1] / default[1]:.2f}; main thread, worker settings / default {worker[0] / default[0]:.2f}")


if __name__ == "__main__":
    main()
