"""The same run against a `ray start --head` cluster joined through RAY_ADDRESS."""

from __future__ import annotations

import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from storage.run_folder import read_records
from tests.helpers.umd_data import make_umd, run_oval

ARGS = ["--detector", "gt", "--segmenter", "gt", "--grounding", "table:builtin", "--grasp", "none", "--no-progress"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ray_cli() -> str:
    path = Path(sys.executable).with_name("ray")
    return str(path) if path.exists() else shutil.which("ray")


@pytest.fixture()
def head(tmp_path):
    """A head node on loopback with token auth, stopped by killing its process group (never `ray stop`,
    which would also stop the test session's own local instance)."""
    # Ray's socket paths must stay under the Unix limit (~107 bytes): a short temp dir, not tmp_path.
    temp_dir = Path(tempfile.mkdtemp(prefix="ray", dir="/tmp"))
    token = tmp_path / "auth_token"
    token.write_text(secrets.token_hex(32))
    port = _free_port()
    env = {**os.environ, "RAY_AUTH_TOKEN_PATH": str(token), "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0",
           "RAY_USAGE_STATS_ENABLED": "0"}
    env.pop("RAY_ADDRESS", None)
    proc = subprocess.Popen(
        [_ray_cli(), "start", "--head", "--block", f"--port={port}", "--num-cpus=2", "--include-dashboard=false",
         "--node-ip-address=127.0.0.1", f"--temp-dir={temp_dir}", "--disable-usage-stats"],
        env=env, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )
    address = f"127.0.0.1:{port}"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                break
        if proc.poll() is not None:
            pytest.fail(f"ray start exited with {proc.returncode}")
        time.sleep(0.2)
    time.sleep(1.0)
    try:
        yield address, env, temp_dir
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            pass
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        # Anything of this cluster that left the process group still names its temp dir.
        subprocess.run(["pkill", "-9", "-f", str(temp_dir)], check=False)
        shutil.rmtree(temp_dir, ignore_errors=True)


def test_label_joins_a_running_cluster_via_ray_address(head, tmp_path):
    address, env, temp_dir = head
    _, manifest = make_umd(tmp_path, scenes=4, seed=2)
    out = tmp_path / "out"
    res = run_oval(["label", str(manifest), "-o", str(out), *ARGS], env={**env, "RAY_ADDRESS": address})
    assert res.returncode == 0, res.stderr[-3000:]
    records = read_records(out)
    assert len(records) > 0 and set(records["status"].to_pylist()) == {"ok"}
    # The run was on the cluster, not on a local instance of its own.
    run = json.loads((out / "run.json").read_text())
    assert run["ray"]["gcs_address"] == address
    assert any(temp_dir.glob("session_*/logs/*"))
