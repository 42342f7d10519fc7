"""Ray's workers get the run's malloc settings (pipeline/ray_runtime.py:WORKER_MALLOC_ENV)."""

from __future__ import annotations

import os

from pipeline.ray_runtime import WORKER_MALLOC_ENV, node_environment, run_in_worker, worker_env


def test_a_ray_worker_allocates_with_the_worker_settings(ray_local):
    for key, value in worker_env().items():
        # os.getenv is pickled by name: the worker reads its own environment, not a copy of the driver's
        assert run_in_worker(os.getenv, key) == value, key


def test_the_settings_are_one_arena_and_fixed_thresholds():
    assert WORKER_MALLOC_ENV["MALLOC_ARENA_MAX"] == "1"
    assert int(WORKER_MALLOC_ENV["MALLOC_MMAP_THRESHOLD_"]) == 32 << 20  # glibc's largest
    assert int(WORKER_MALLOC_ENV["MALLOC_TRIM_THRESHOLD_"]) > int(WORKER_MALLOC_ENV["MALLOC_MMAP_THRESHOLD_"])


def test_a_setting_in_the_driver_environment_wins(monkeypatch):
    monkeypatch.setenv("MALLOC_ARENA_MAX", "4")
    env = worker_env()
    assert env["MALLOC_ARENA_MAX"] == "4"
    assert env["MALLOC_TRIM_THRESHOLD_"] == WORKER_MALLOC_ENV["MALLOC_TRIM_THRESHOLD_"]


def test_the_driver_environment_is_left_as_it_was(monkeypatch):
    monkeypatch.setenv("OVAL_TEST_KEPT", "mine")
    monkeypatch.delenv("OVAL_TEST_UNSET", raising=False)
    with node_environment({"OVAL_TEST_KEPT": "node", "OVAL_TEST_UNSET": "node"}):
        assert os.environ["OVAL_TEST_KEPT"] == os.environ["OVAL_TEST_UNSET"] == "node"  # what Ray's node inherits
    assert os.environ["OVAL_TEST_KEPT"] == "mine"
    assert "OVAL_TEST_UNSET" not in os.environ
