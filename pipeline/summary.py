"""The run summary, computed from the records on disk, and run.json."""

from __future__ import annotations

import platform
import subprocess
from collections import Counter
from importlib import metadata
from pathlib import Path
from typing import Any

import pyarrow.compute as pc

from schemas.record import STAGES
from schemas.status import Status
from storage.run_folder import read_records

_PACKAGES = ("oval-prompt", "ray", "pyarrow", "numpy", "torch", "transformers", "opencv-python-headless", "open3d")


def package_versions() -> dict[str, str | None]:
    out: dict[str, str | None] = {"python": platform.python_version()}
    for name in _PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def git_revision() -> str | None:
    """The checkout's commit (with '+dirty' when it has changes), or None outside a git checkout."""
    here = Path(__file__).resolve().parent
    try:
        rev = subprocess.run(
            ["git", "-C", str(here), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(here), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True, text=True, timeout=5, check=True,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return rev + ("+dirty" if dirty else "")


def record_stats(out: Path) -> dict[str, Any]:
    """Counts and per-stage times over every record of the run."""
    table = read_records(out, ["item_id", "task", "object_label", "status", "stage_ms"], must_exist=False)
    n = len(table)
    stage_ms = table.column("stage_ms").combine_chunks() if n else None
    per_stage = {}
    for s in STAGES:
        if stage_ms is None:
            per_stage[s] = {"mean_ms": 0.0, "total_s": 0.0}
            continue
        col = pc.fill_null(stage_ms.field(s), 0.0)
        total = pc.sum(col).as_py() or 0.0
        per_stage[s] = {"mean_ms": round(total / n, 3), "total_s": round(total / 1000.0, 3)}
    statuses = Counter(table.column("status").to_pylist())
    return {
        "records": n,
        "items": len(set(table.column("item_id").to_pylist())),
        "by_status": dict(sorted(statuses.items())),
        "by_task": dict(sorted(Counter(table.column("task").to_pylist()).items())),
        "by_object": dict(sorted(Counter(str(x) for x in table.column("object_label").to_pylist()).items())),
        "stage_time": per_stage,
    }


def all_ok(stats: dict[str, Any]) -> bool:
    return set(stats["by_status"]) <= {Status.OK.value}


def format_summary(summary: dict[str, Any]) -> str:
    """The human-readable summary printed at the end of a run."""
    stats, this = summary["records"], summary["this_run"]
    lines = [
        f"records: {stats['records']} over {stats['items']} items  ->  {summary['out']}/records/",
        "by status: " + ", ".join(f"{k} {v}" for k, v in stats["by_status"].items()),
        f"this run: {this['records_written']} records, {this['items_processed']} items in {this['wall_s']:.1f} s "
        f"({this['items_per_s']:.2f} items/s; Ray start {summary['ray_startup_s']:.1f} s)",
        "stage time (mean ms per record): "
        + ", ".join(f"{s} {v['mean_ms']:.2f}" for s, v in stats["stage_time"].items()),
    ]
    if summary.get("grounding_usage"):
        usage = summary["grounding_usage"]
        lines.append("grounding: " + ", ".join(f"{k} {v}" for k, v in usage.items()))
    return "\n".join(lines)
