"""Shared fixtures: one local Ray instance per test session, on loopback."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# Ray workers inherit the driver's environment: keep Ray on loopback and let workers import test plugins
# (e.g. `tests.helpers.some_backend` specs).
os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
os.environ.pop("RAY_ADDRESS", None)  # tests start their own Ray; never join an outside cluster
os.environ["HF_HUB_OFFLINE"] = "1"  # no model hub: tests build tiny models themselves
os.environ["TRANSFORMERS_OFFLINE"] = "1"
os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
os.environ["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH", "")) if p)
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


@pytest.fixture(scope="session")
def ray_local():
    """A 2-CPU local Ray for the whole session (started on first use)."""
    from pipeline.ray_runtime import connect

    connect(num_cpus=2)
    yield
    import ray

    ray.shutdown()
