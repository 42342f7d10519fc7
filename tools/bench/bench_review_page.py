"""`oval audit` on a large run whose records carry a `quality` struct: the review page sorted worst first.

Times, side by side on the same run, the report with `--sort quality` (the N worst records) and with
`--sort item` (a hash sample), and the full sort of every record alone.

    python tools/bench/bench_review_page.py [--records 30000] [--sample 200]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_audit import _assets, write_run  # noqa: E402

from storage.run_folder import read_records  # noqa: E402
from tools.audit import build_report  # noqa: E402
from tools.audit.order import sort_rows  # noqa: E402

QUALITY = pa.struct([pa.field("score", pa.float32()), pa.field("flags", pa.list_(pa.string()))])
FLAGS = (["whole_object"], [], ["tiny_part"], [], ["fragmented", "reprompted"], [])


def add_quality(out: Path) -> None:
    rng = np.random.default_rng(0)
    for shard in sorted((out / "records").glob("*.parquet")):
        t = pq.read_table(shard)
        q = [{"score": float(s), "flags": FLAGS[i % len(FLAGS)]} for i, s in enumerate(rng.random(t.num_rows))]
        pq.write_table(t.append_column("quality", pa.array(q, QUALITY)), shard)


def _time(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--records", type=int, default=30000)
    ap.add_argument("--sample", type=int, default=200)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        (root / "img").mkdir()
        write_run(root / "run", args.records, _assets(root / "img", 50))
        add_quality(root / "run")
        rows = read_records(root / "run").to_pylist()
        res = {
            f"sort all {args.records} by quality": _time(lambda: sort_rows(rows, "quality")),
            f"report --sort quality -n {args.sample}": _time(
                lambda: build_report(root / "run", root / "rq", args.sample, progress=False, sort="quality")
            ),
            f"report --sort item -n {args.sample}": _time(
                lambda: build_report(root / "run", root / "ri", args.sample, progress=False, sort="item")
            ),
        }
        print(f"records {args.records}, with quality; seconds")
        for k, v in res.items():
            print(f"{k:<36}{v:>9.3f}")
        base = res[f"report --sort item -n {args.sample}"]
        print(f"quality/item report ratio: {res[f'report --sort quality -n {args.sample}'] / base:.2f}")


if __name__ == "__main__":
    main()
