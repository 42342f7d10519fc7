"""Starting or joining Ray. A local Ray stays on 127.0.0.1: no port of it listens on other interfaces."""

from __future__ import annotations

import os
import time
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

# Ray Data hands each stage actor its context and transformer through the object store, and Ray 2.61's
# driver logs one error line per run for an actor so created that may restart ("... has constructor
# arguments in the object store and max_restarts > 0", ray-project/ray#57733; Ray Data keeps those objects
# alive, so the restart works). The C++ log level is the one switch for it that is not deprecated (setting
# max_restarts through map_batches is). It is raised in the driver only: os.putenv reaches the driver's C++
# logger but not os.environ, from which Ray starts its node processes, so the raylet, GCS and workers keep
# their levels and log files. A RAY_BACKEND_LOG_LEVEL the user set wins.
BACKEND_LOG_LEVEL_ENV = "RAY_BACKEND_LOG_LEVEL"
DRIVER_BACKEND_LOG_LEVEL = "fatal"

LOOPBACK_ENV = {
    "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0",  # node IP 127.0.0.1, listen on loopback only
    "RAY_USAGE_STATS_ENABLED": "0",
}


# glibc's malloc in Ray's worker processes (see connect; a value already in the driver's environment wins).
# Ray Data runs an actor's batches in a thread of the worker, not its main thread, and glibc gives such a
# thread a malloc arena of its own. With one arena and these thresholds, SAM ViT-B inside `oval label` went
# from 0.87 to 0.98 of the bare model with one torch thread, 0.86 to 0.89-0.92 with two (docs/vision.md;
# a first probe had the encoder 20-25 % slower in a second thread of one process, which
# tools/bench/bench_malloc_arena.py did not reproduce later). One arena alone gives the main arena's habits:
# its heap's free top is handed back to the kernel whenever it passes a threshold that glibc moves with
# each large free, so a stage batch's images and masks come back as fresh pages next batch (~500 minor
# faults an item for the gt stages). The fixed thresholds keep up to 256 MiB of freed heap for the next
# batch and put every block under 32 MiB (glibc's largest threshold) in the heap; larger blocks are still
# mapped and unmapped each time.
WORKER_MALLOC_ENV = {
    "MALLOC_ARENA_MAX": "1",
    "MALLOC_MMAP_THRESHOLD_": str(32 << 20),
    "MALLOC_TRIM_THRESHOLD_": str(256 << 20),
}


def worker_env() -> dict[str, str]:
    """The environment variables every Ray worker of a run gets (WORKER_MALLOC_ENV, the driver's values first)."""
    return {key: os.environ.get(key, value) for key, value in WORKER_MALLOC_ENV.items()}


@contextmanager
def node_environment(env: dict[str, str]) -> Iterator[None]:
    """`env` in os.environ while a local Ray starts, so that its node processes inherit it and hand it to the
    workers they start (those started ahead, too, which a job's runtime_env would bypass: measured, a
    2,000-item run took 1.3-1.6 s longer with the settings as a runtime_env); the driver's environment after
    is as it was before."""
    before = {key: os.environ.get(key) for key in env}
    os.environ.update(env)
    try:
        yield
    finally:
        for key, value in before.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


def loopback_env() -> None:
    """Keep a local Ray on loopback and quiet; set before ray is imported by anything that starts it."""
    for key, value in LOOPBACK_ENV.items():
        os.environ.setdefault(key, value)
    os.environ.setdefault("RAY_DATA_LOGGING_CONFIG", str(Path(__file__).with_name("ray_data_logging.yaml")))


def quiet_driver_log() -> None:
    """Only fatal C++ log lines from this process (see DRIVER_BACKEND_LOG_LEVEL); call before ray.init."""
    if BACKEND_LOG_LEVEL_ENV not in os.environ:
        os.putenv(BACKEND_LOG_LEVEL_ENV, DRIVER_BACKEND_LOG_LEVEL)


def connect(address: str = "", num_cpus: int | None = None) -> float:
    """Join `address` (or RAY_ADDRESS), else start a local instance; reuse one already running.

    Returns the seconds it took (0 when Ray was already up).
    """
    loopback_env()
    import ray

    if ray.is_initialized():
        quiet_ray_data()
        return 0.0
    start = time.perf_counter()
    quiet_driver_log()
    address = address or os.environ.get("RAY_ADDRESS", "")
    common = {"include_dashboard": False, "log_to_driver": False, "logging_level": "WARNING"}
    if address:
        # The cluster's workers are started by its own nodes: the settings go with the job.
        ray.init(address=address, runtime_env={"env_vars": worker_env()}, **common)
    else:
        from ray._private import ray_constants

        if ray_constants.ENABLE_RAY_CLUSTER:
            raise RuntimeError(
                "ray was imported before RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0 was set, so a local Ray would listen "
                "on every interface: import pipeline (or set the variable) before importing ray"
            )
        cpus = max(num_cpus or 0, os.cpu_count() or 1)
        with node_environment(worker_env()):
            ray.init(num_cpus=cpus, **common)
        ip = ray.util.get_node_ip_address()
        if not ip.startswith("127."):
            ray.shutdown()
            raise RuntimeError(f"local Ray took node address {ip}, not loopback; refusing to run")
    quiet_ray_data()
    return time.perf_counter() - start


def cluster_info() -> dict[str, object]:
    """Which Ray the run used: recorded in run.json."""
    import ray

    ctx = ray.get_runtime_context()
    return {"gcs_address": ctx.gcs_address, "nodes": len(ray.nodes()), "cpus": ray.cluster_resources().get("CPU")}


def quiet_ray_data() -> None:
    """The run draws its own progress bar; Ray Data's bars and advisory warnings would bury it."""
    import ray

    warnings.filterwarnings("ignore", category=UserWarning, module=r"ray\.data\..*")
    ctx = ray.data.DataContext.get_current()
    ctx.enable_progress_bars = False
    ctx.print_on_execution_start = False


def run_in_worker(fn: Any, *args: Any, num_cpus: float = 1) -> Any:
    """`fn(*args)` in a task on the connected Ray (for benchmarks that compare a worker with a plain process)."""
    import ray

    return ray.get(ray.remote(num_cpus=num_cpus)(fn).remote(*args))
