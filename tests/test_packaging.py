"""The wheel carries what the code reads at run time: presets, report assets, the builtin table.

Builds the wheel from a copy of the source tree (so the tree gets no build/ or egg-info) without build
isolation (offline: the environment's setuptools builds it; it must be >= 77, the first to take
`project.license` as an SPDX string). About 6 s on the 2-core build machine.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
NEEDED = [
    "pipeline/presets/oval-prompt.toml",
    "pipeline/presets/vlpart.toml",
    "stages/ground/builtin_table.toml",
    "tools/audit/assets/report.css",
    "tools/audit/assets/report.js",
]


def _setuptools_version() -> tuple[int, ...]:
    setuptools = pytest.importorskip("setuptools")
    return tuple(int(p) for p in setuptools.__version__.split(".")[:2] if p.isdigit())


def test_wheel_contains_presets_assets_and_builtin_table(tmp_path):
    if _setuptools_version() < (77,):
        pytest.skip("setuptools >= 77 is needed to build (SPDX license string)")
    src = tmp_path / "src"
    shutil.copytree(
        ROOT, src,
        ignore=shutil.ignore_patterns(".git", ".venv", "build", "*.egg-info", "__pycache__", ".ruff_cache", "tests"),
    )
    res = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", str(src),
         "-w", str(tmp_path / "whl")],
        capture_output=True, text=True, timeout=120,
    )
    assert res.returncode == 0, res.stderr[-2000:]
    (wheel,) = (tmp_path / "whl").glob("oval_prompt-*.whl")
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
        meta = next(n for n in names if n.endswith(".dist-info/METADATA"))
        metadata = z.read(meta).decode("utf-8")
    missing = [n for n in NEEDED if n not in names]
    assert missing == []
    assert "License-Expression: Apache-2.0" in metadata.splitlines()
    assert "tools/cli.py" in names and "storage/atomic.py" in names
    assert not any(n.startswith("tests/") for n in names)
    for needed in NEEDED:  # every file the test names is a real file of the tree
        assert (ROOT / needed).is_file()
