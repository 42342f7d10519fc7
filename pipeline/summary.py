"""The run summary, computed from the records on disk, and run.json."""

from __future__ import annotations

import platform
import subprocess
import time
from collections import Counter
from dataclasses import dataclass, field
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.compute as pc

from schemas.record import RECORD_SCHEMA, STAGES
from schemas.status import FAILED, Status
from storage.keys import KeySet, digests
from storage.run_folder import Location, iter_shards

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


def record_stats(out: Location) -> dict[str, Any]:
    """Counts and per-stage times over every record of the run, from a few columns of one shard at a time:
    running counts, and the items as 16-byte digests of their ids (storage/keys.py), so that the memory
    this takes does not grow with the records' contents."""
    n = 0
    statuses: Counter[str] = Counter()
    tasks: Counter[str] = Counter()
    objects: Counter[str] = Counter()
    totals = dict.fromkeys(STAGES, 0.0)
    items = []
    for _, table in iter_shards(out, ["item_id", "task", "object_label", "status", "stage_ms"]):
        n += len(table)
        for col in ("item_id", "task", "object_label", "status"):
            if col not in table.column_names:
                table = table.append_column(col, pa.nulls(len(table), RECORD_SCHEMA.field(col).type))
        for counter, col in ((statuses, "status"), (tasks, "task"), (objects, "object_label")):
            counts = table.column(col).value_counts()
            counter.update({str(v) if col == "object_label" else v: c
                            for v, c in zip(counts.field("values").to_pylist(), counts.field("counts").to_pylist(),
                                            strict=True)})
        if "stage_ms" in table.column_names and len(table):
            stage_ms = table.column("stage_ms").combine_chunks()
            for s in STAGES:
                if s in {f.name for f in stage_ms.type}:
                    totals[s] += pc.sum(pc.fill_null(stage_ms.field(s), 0.0)).as_py() or 0.0
        items.append(digests(table.column("item_id").to_pylist()))
    per_stage = {s: {"mean_ms": round(totals[s] / n, 3) if n else 0.0, "total_s": round(totals[s] / 1000.0, 3)}
                 for s in STAGES}
    return {
        "records": n,
        "items": len(KeySet(items)),
        "by_status": dict(sorted(statuses.items())),
        "by_task": dict(sorted(tasks.items())),
        "by_object": dict(sorted(objects.items())),
        "stage_time": per_stage,
    }


def exit_code(stats: dict[str, Any], strict: bool = False) -> int:
    """`oval label`'s exit code for a run that completed: 1 when a record failed (FAILED: bad_input,
    llm_error, error), or with `strict` when any record is not ok; else 0."""
    statuses = set(stats["by_status"])
    if strict:
        return 0 if statuses <= {Status.OK.value} else 1
    return 1 if statuses & {s.value for s in FAILED} else 0


class RunClock:
    """When the run started, how long setting up (Ray) took, and how long the labelling itself took."""

    def __init__(self) -> None:
        self.started = datetime.now(UTC)
        self._t0 = time.perf_counter()
        self._ready: float | None = None
        self.ray_startup_s = 0.0
        self.finished: datetime | None = None
        self._end: float | None = None

    def ready(self, ray_startup_s: float) -> None:
        """Ray is up (it took `ray_startup_s`, 0 when it was already running): the labelling starts."""
        self.ray_startup_s = ray_startup_s
        self._ready = time.perf_counter()

    def stop(self) -> None:
        self._end = time.perf_counter()
        self.finished = datetime.now(UTC)

    @property
    def setup_s(self) -> float:
        return (self._ready or self._t0) - self._t0

    @property
    def wall_s(self) -> float:
        ready = self._ready or self._t0
        return (self._end or ready) - ready


@dataclass
class RunReport:
    """What run.json says about this run beyond the records on disk; the run fills it in as it goes."""

    out: Location  # a local folder, or a prefix in object storage (storage/objects.py)
    manifest: Path | str  # a local path, or a URI (storage/fs.py)
    resumed: bool
    backends: dict[str, str]
    config: dict[str, Any]  # the resolved config, secrets redacted
    clock: RunClock = field(default_factory=RunClock)
    ray: dict[str, Any] = field(default_factory=dict)  # which Ray ran it (address, nodes, CPUs)
    records_written: int = 0
    items_processed: int = 0
    grounding_usage: dict[str, Any] = field(default_factory=dict)
    grounding: dict[str, Any] = field(default_factory=dict)  # the grounder's info: its store, output format


def run_summary(report: RunReport) -> dict[str, Any]:
    """The run's summary (run.json): this run's counts and times, and the stats of every record in OUT."""
    clock, wall = report.clock, report.clock.wall_s
    return {
        "out": str(report.out),
        "manifest": str(report.manifest),
        "started": clock.started.isoformat(),
        "finished": (clock.finished or datetime.now(UTC)).isoformat(),
        "resumed": report.resumed,
        "ray_startup_s": round(clock.ray_startup_s, 3),
        "ray": report.ray,
        "setup_s": round(clock.setup_s, 3),
        "this_run": {
            "records_written": report.records_written,
            "items_processed": report.items_processed,
            "wall_s": round(wall, 3),
            "items_per_s": round(report.items_processed / wall, 3) if wall > 0 else 0.0,
            "records_per_s": round(report.records_written / wall, 3) if wall > 0 else 0.0,
        },
        "records": record_stats(report.out),
        "grounding_usage": report.grounding_usage,
        "grounding": report.grounding,
        "backends": report.backends,
        "config": report.config,
        "versions": package_versions(),
        "git_revision": git_revision(),
    }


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
