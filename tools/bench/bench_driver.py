"""The driver's own work for a corpus of N items, without Ray or images: check the manifest, write the run's
part files with half the records already on disk (a `--resume`), then the run summary over every record.
The corpus is made in one process; the driver's work runs in a fresh one, which reports its peak RSS
(ru_maxrss: the whole process, Python and pyarrow included); sizes the full pipeline cannot
reach on a small machine in minutes (200,000 items and more) are measured here.

    .venv/bin/python tools/bench/bench_driver.py --sizes 2000 20000 200000
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pyarrow as pa


def _manifest(n: int, path: Path) -> Path:
    from manifests.io import write_manifest
    from schemas.manifest import MANIFEST_SCHEMA

    ids = [f"tools/knife_{i % 48:02d}/knife_{i:07d}_rgb.jpg" for i in range(n)]
    table = pa.table({
        "item_id": ids,
        "rgb_path": [f"/data/umd/{i}" for i in ids],
        "depth_path": [f"/data/umd/{i}".replace("_rgb.jpg", "_depth.png") for i in ids],
        "label_path": [f"/data/umd/{i}".replace("_rgb.jpg", "_label.mat") for i in ids],
        "tasks": [["grasp", "cut"]] * n,
        "objects": [["knife"]] * n,
    })
    full = pa.table({name: table.column(name) if name in table.column_names
                     else pa.nulls(n, MANIFEST_SCHEMA.field(name).type) for name in MANIFEST_SCHEMA.names})
    return write_manifest(full.cast(MANIFEST_SCHEMA), path)


def _half_written(manifest: Path, out: Path, shard_records: int) -> None:
    """Records for the first task of every item, in shards of `shard_records` (written before timing)."""
    import pyarrow.parquet as pq

    from schemas.record import new_record, records_table
    from storage.run_folder import write_shard

    for batch in pq.ParquetFile(manifest).iter_batches(batch_size=shard_records, columns=["item_id", "rgb_path"]):
        rows = []
        for item_id, rgb in zip(batch.column(0).to_pylist(), batch.column(1).to_pylist(), strict=True):
            rec = new_record({"item_id": item_id, "rgb_path": rgb, "objects": ["knife"]}, "grasp")
            rec["status"], rec["object_label"] = "ok", "knife"
            rows.append(rec)
        write_shard(out, records_table(rows))


def setup(n: int, tmp: Path) -> None:
    _half_written(_manifest(n, tmp / "m.parquet"), tmp / "out", 1024)


def child(n: int, tmp: Path) -> dict:
    from pipeline.summary import record_stats
    from pipeline.todo import count_manifest, write_todo
    from storage.run_folder import written_key_set

    manifest, out = tmp / "m.parquet", tmp / "out"
    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t0 = time.perf_counter()
    rows = count_manifest(manifest)
    done = written_key_set(out)
    todo = write_todo(out, manifest, rows, done, batch_size=16, workers=2)
    stats = record_stats(out)
    wall = time.perf_counter() - t0
    assert todo.tasks == n and stats["records"] == n and stats["items"] == n
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return {"items": n, "parts": len(todo.parts), "driver_s": round(wall, 2), "key_bytes": done.nbytes,
            "peak_rss_mib": round(peak / 1024, 1), "rss_before_mib": round(base / 1024, 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[2000, 20000, 200000])
    ap.add_argument("--child", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--setup", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--tmp", type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.setup:
        setup(args.setup, args.tmp)
        return
    if args.child:
        print(json.dumps(child(args.child, args.tmp)))
        return
    results = {}
    for n in args.sizes:
        with tempfile.TemporaryDirectory(prefix="bench-driver-") as tmp:
            me = [sys.executable, "-m", "tools.bench.bench_driver", "--tmp", tmp]
            subprocess.run([*me, "--setup", str(n)], check=True)
            res = subprocess.run([*me, "--child", str(n)], capture_output=True, text=True, check=True)
            results[n] = json.loads(res.stdout.strip().splitlines()[-1])
            print(json.dumps(results[n]), flush=True)
    small, large = results[min(results)], results[max(results)]
    print("peak driver RSS (MiB): " + " / ".join(f"{n}: {r['peak_rss_mib']:.0f}" for n, r in results.items())
          + f"  (largest / smallest = {large['peak_rss_mib'] / small['peak_rss_mib']:.2f})")


if __name__ == "__main__":
    main()
