"""`oval label`: the whole run from a manifest to records, resumable after any kill."""

from __future__ import annotations

import copy
import fcntl
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import pyarrow as pa
from tqdm import tqdm

from manifests.io import read_manifest
from pipeline.build import backend_specs, grounder_options, run_context, uses_grounder, validate_backends
from pipeline.config import RunConfig, redacted, with_absolute_paths
from pipeline.records import finalize
from pipeline.summary import git_revision, package_versions, record_stats
from stages.base import Resources
from storage.errors import RunError, SpecError
from storage.run_folder import LOCK_FILE, RunFolder, load_run_json, write_run_json, write_shard, written_keys


def usage_error_in(exc: BaseException) -> BaseException | None:
    """The SpecError (a backend that cannot be built or loaded) behind an exception Ray wraps, if any.

    A stage actor whose backend fails to load keeps the SpecError and raises it on its first batch
    (pipeline/actors.py), so it reaches here as an exception: Ray's task error is a subclass of the error
    it carries (as `cause`), with Ray's traceback as its text; the SpecError itself is the cause."""
    seen: set[int] = set()
    todo = [exc]
    while todo:
        e = todo.pop()
        if e is None or id(e) in seen:
            continue
        seen.add(id(e))
        if isinstance(e, SpecError) and not isinstance(getattr(e, "cause", None), SpecError):
            return e
        todo.extend(x for x in (getattr(e, "cause", None), e.__cause__, e.__context__) if isinstance(x, BaseException))
    return None


def remaining_items(items: pa.Table, done: set[tuple[str, str]]) -> pa.Table:
    """The manifest rows that still have tasks without a record, with only those tasks."""
    if not done:
        return items
    keep, tasks = [], []
    for i, (item_id, item_tasks) in enumerate(
        zip(items.column("item_id").to_pylist(), items.column("tasks").to_pylist(), strict=True)
    ):
        todo = [t for t in item_tasks if (item_id, t) not in done]
        if todo:
            keep.append(i)
            tasks.append(todo)
    table = items.take(pa.array(keep, pa.int64()))
    idx = table.schema.get_field_index("tasks")
    return table.set_column(idx, "tasks", pa.array(tasks, type=table.schema.field("tasks").type))


def check_out_dir(out: Path, resume: bool) -> None:
    if out.exists() and not out.is_dir():
        raise RunError(f"output {out} exists and is not a directory")
    if out.exists() and any(p.name != LOCK_FILE for p in out.iterdir()) and not resume:
        raise RunError(f"output {out} is not empty: pass --resume to continue that run (it is never overwritten)")


def check_same_backends(out: Path, config: RunConfig) -> None:
    """--resume continues a run; records of other backends would be mixed in silently, so refuse."""
    previous = load_run_json(out)
    if previous is None:
        return
    before = previous.get("backends")
    now = backend_specs(config)
    if before and before != now:
        changed = ", ".join(f"{k}: {before.get(k)!r} -> {now.get(k)!r}" for k in now if before.get(k) != now.get(k))
        raise RunError(f"--resume with other backends than the run in {out} ({changed}): use a new output folder")


@contextmanager
def run_lock(out: Path) -> Iterator[None]:
    """One run writes an OUT at a time (a second one would delete the first one's temp shards)."""
    with open(RunFolder(out).lock, "w") as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise RunError(f"another `oval label` is writing to {out}") from None
        yield


def label(
    manifest_path: str | Path,
    out: str | Path,
    config: RunConfig,
    resume: bool = False,
    progress: bool | None = None,
) -> dict[str, Any]:
    """Label every (item, task) of the manifest that has no record in OUT yet. Returns the summary."""
    out = Path(out).resolve()
    config = with_absolute_paths(copy.deepcopy(config))
    check_out_dir(out, resume)
    items = read_manifest(manifest_path)
    if config.run.limit:
        items = items.slice(0, config.run.limit)
    resources = validate_backends(config, out)
    if resume:
        check_same_backends(out, config)
    out.mkdir(parents=True, exist_ok=True)
    with run_lock(out):
        return _label(manifest_path, out, config, resume, progress, items, resources)


def _label(
    manifest_path: str | Path,
    out: Path,
    config: RunConfig,
    resume: bool,
    progress: bool | None,
    items: pa.Table,
    resources: dict[str, Resources],
) -> dict[str, Any]:
    RunFolder(out).remove_temp_files()
    todo = remaining_items(items, written_keys(out) if resume else set())
    n_records = sum(len(t) for t in todo.column("tasks").to_pylist())

    from pipeline.grounder_actor import RemoteGrounder, start_grounder_actor, stop_grounder_actor
    from pipeline.plan import build_dataset, record_batches
    from pipeline.ray_runtime import cluster_info, connect

    started = datetime.now(UTC)
    t0 = time.perf_counter()
    ray_s = connect(config.run.ray_address, config.run.workers)
    t1 = time.perf_counter()
    written = 0
    show = config.run.progress if progress is None else progress
    # One grounder per run, in front of the prompt store: every worker asks it through a proxy.
    actor = None
    usage: dict[str, Any] = {}
    try:
        if uses_grounder(config) and len(todo):
            actor = start_grounder_actor(uuid.uuid4().hex[:12], config.grounding.backend, grounder_options(config),
                                         run_context(config, out))
        with tqdm(total=n_records, desc="labelling", unit="rec", disable=not show, dynamic_ncols=True) as bar:
            if len(todo):
                grounder = RemoteGrounder(actor) if actor is not None else None
                for batch in record_batches(build_dataset(todo, config, out, resources, grounder)):
                    if len(batch):
                        write_shard(out, finalize(batch))
                        written += len(batch)
                        bar.update(len(batch))
    except Exception as exc:
        cause = usage_error_in(exc)
        if cause is not None:
            # e.g. a checkpoint that cannot load inside a Ray actor: one clear line, not Ray's traceback.
            raise SpecError(str(cause)) from None
        raise
    finally:
        if actor is not None:
            usage = stop_grounder_actor(actor)
    wall = time.perf_counter() - t1
    summary = {
        "out": str(out),
        "manifest": str(Path(manifest_path).resolve()),
        "started": started.isoformat(),
        "finished": datetime.now(UTC).isoformat(),
        "resumed": resume,
        "ray_startup_s": round(ray_s, 3),
        "ray": cluster_info(),
        "setup_s": round(t1 - t0, 3),
        "this_run": {
            "records_written": written,
            "items_processed": len(todo),
            "wall_s": round(wall, 3),
            "items_per_s": round(len(todo) / wall, 3) if wall > 0 else 0.0,
            "records_per_s": round(written / wall, 3) if wall > 0 else 0.0,
        },
        "records": record_stats(out),
        "grounding_usage": usage,
        "backends": backend_specs(config),
        "config": redacted(config),
        "versions": package_versions(),
        "git_revision": git_revision(),
    }
    write_run_json(out, summary)
    return summary
