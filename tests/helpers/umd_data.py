"""Small synthesized UMD-layout corpora for tests, and a way to run `oval` in a subprocess."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa

from manifests.io import write_manifest
from manifests.umd import build_umd_manifest
from schemas.vocab import UMD_AFFORDANCE_IDS
from storage.datafiles import load_label
from tools.synth.umd import synth_umd

ROOT = Path(__file__).resolve().parents[2]
OVAL = [sys.executable, "-m", "tools.cli"]


def make_umd(folder: Path, scenes: int, seed: int = 0) -> tuple[Path, Path]:
    """Synthesize `scenes` frames and write their manifest; returns (dataset root, manifest path)."""
    root = folder / "umd"
    synth_umd(root, scenes, seed)
    manifest = write_manifest(build_umd_manifest(root), folder / "manifest.parquet")
    return root, manifest


def gt_mask(label_path: str, task: str) -> np.ndarray:
    return load_label(label_path) == UMD_AFFORDANCE_IDS[task]


def run_oval(args: list[str], env: dict[str, str] | None = None, timeout: float = 300) -> subprocess.CompletedProcess:
    full_env = {**os.environ, **(env or {})}
    return subprocess.run(
        [*OVAL, *args], cwd=ROOT, env=full_env, capture_output=True, text=True, timeout=timeout
    )


def by_key(table: pa.Table) -> dict[tuple[str, str], dict]:
    return {(r["item_id"], r["task"]): r for r in table.to_pylist()}
