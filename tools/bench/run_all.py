"""Every benchmark once, at sizes that finish in minutes on 2 cores (`make bench`). Each prints its own
side-by-side figures; see each script's --help for full-size runs."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
BENCHES = [
    ["bench_pipeline.py", "--sizes", "200", "2000"],
    ["bench_stage_loop.py", "--items", "640", "--repeat", "1"],
    ["bench_grounding.py", "--items", "1000", "10000"],
    ["bench_grasp.py", "--scenes", "30", "--seed", "0"],
    ["bench_wfb.py", "--images", "60", "--frames", "0"],
    ["bench_vision.py", "--images", "8", "--batch-sizes", "1,2,4,8", "--repeat", "3"],
    ["bench_audit.py"],
    ["bench_synth.py", "--frames", "34"],
]


def main() -> int:
    failed = []
    for script, *args in BENCHES:
        print(f"\n=== {script} {' '.join(args)}", flush=True)
        if subprocess.run([sys.executable, str(HERE / script), *args], cwd=ROOT).returncode != 0:
            failed.append(script)
    if failed:
        print(f"failed: {', '.join(failed)}")
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
