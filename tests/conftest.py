"""Shared fixtures: one local Ray instance per test session, on loopback."""

from __future__ import annotations

import atexit
import os
import shutil
import sys
import tempfile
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
# Loopback servers are never reached through a proxy a developer's environment may name (the LLM client
# trusts HTTPS_PROXY / HTTP_PROXY / NO_PROXY as the openai SDK does).
for _name in ("NO_PROXY", "no_proxy"):
    os.environ[_name] = ",".join(p for p in ("127.0.0.1", "localhost", os.environ.get(_name, "")) if p)
# The user-level prompt store (cache/store.py:default_store_dir) is never the real ~/.cache in tests: the
# session's fallback is a temp dir, and each test gets a store of its own (the fixture below), so one
# test's answers never turn another test's requests into store hits.
_SESSION_CACHE = tempfile.mkdtemp(prefix="oval-test-cache-")
atexit.register(shutil.rmtree, _SESSION_CACHE, True)
os.environ["XDG_CACHE_HOME"] = _SESSION_CACHE
os.environ["OVAL_PROMPT_STORE"] = os.path.join(_SESSION_CACHE, "oval-prompt", "prompt-store")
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


@pytest.fixture(autouse=True)
def own_prompt_store(tmp_path_factory, monkeypatch):
    """This test's user-level prompt store ($OVAL_PROMPT_STORE), empty at the start."""
    path = tmp_path_factory.mktemp("user-cache") / "prompt-store"
    monkeypatch.setenv("OVAL_PROMPT_STORE", str(path))
    return path
