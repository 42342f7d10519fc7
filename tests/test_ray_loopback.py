"""Local Ray stays on loopback: no listener on the machine's outward address."""

from __future__ import annotations

import os
import subprocess
import sys

from tests.helpers.umd_data import ROOT


def test_importing_pipeline_first_keeps_ray_on_loopback():
    env = {k: v for k, v in os.environ.items() if k != "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"}
    code = "import pipeline, ray; from ray._private import ray_constants as c; print(c.ENABLE_RAY_CLUSTER)"
    res = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "False"


def test_ray_imported_too_early_is_refused():
    env = {k: v for k, v in os.environ.items() if k != "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"}
    code = "import ray\nfrom pipeline.ray_runtime import connect\nconnect(num_cpus=1)"
    res = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert res.returncode != 0
    assert "listen on every interface" in res.stderr


def test_the_session_ray_node_is_on_loopback(ray_local):
    import ray

    assert ray.util.get_node_ip_address().startswith("127.")
