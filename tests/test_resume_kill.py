"""A run SIGKILLed part way, then --resume: exactly the record set of an uninterrupted run."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from collections import Counter

import numpy as np
import pytest

from pipeline.config import load_config
from pipeline.run import label
from schemas.rle import decode_mask
from storage.run_folder import read_records
from tests.helpers.umd_data import OVAL, ROOT, make_umd, run_oval

ARGS = ["--detector", "gt", "--segmenter", "gt", "--grounding", "table:builtin", "--grasp", "none",
        "--batch-size", "1", "--workers", "1", "--no-progress"]
# One manifest row per stage batch, so the run writes many small shards and the kill lands between them.
SMALL_BATCHES = "[detector]\nbatch_size = 1\n[grounding]\nbatch_size = 1\n[segmenter]\nbatch_size = 1\n"


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    return make_umd(tmp_path_factory.mktemp("umd"), scenes=10, seed=5)


def _kill_after_first_shard(manifest, out, args, timeout=180.0) -> int:
    """Start `oval label` in its own process group and SIGKILL the group once a shard is on disk."""
    proc = subprocess.Popen([*OVAL, "label", str(manifest), "-o", str(out), *args], cwd=ROOT,
                            env=dict(os.environ), start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + timeout
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            if list((out / "records").glob("shard-*.parquet")):
                break
            time.sleep(0.05)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(30)
    return len(list((out / "records").glob("shard-*.parquet")))


def test_sigkill_then_resume_gives_the_uninterrupted_record_set(corpus, ray_local, tmp_path):
    _, manifest = corpus
    config = tmp_path / "run.toml"
    config.write_text(SMALL_BATCHES)
    args = [*ARGS, "--config", str(config)]
    reference = read_records(_reference_run(manifest, tmp_path / "ref"))

    out = tmp_path / "killed"
    shards_before = _kill_after_first_shard(manifest, out, args)
    partial = read_records(out)
    assert shards_before >= 1 and 0 < len(partial) < len(reference), "the kill must land part way"

    done = run_oval(["label", str(manifest), "-o", str(out), "--resume", *args])
    assert done.returncode == 0, done.stderr[-2000:]
    resumed = read_records(out)

    keys = Counter(zip(resumed["item_id"].to_pylist(), resumed["task"].to_pylist(), strict=True))
    assert max(keys.values()) == 1, "no record twice"
    ref = {(r["item_id"], r["task"]): r for r in reference.to_pylist()}
    got = {(r["item_id"], r["task"]): r for r in resumed.to_pylist()}
    assert set(got) == set(ref), "no record missing"
    for key, rec in got.items():
        np.testing.assert_array_equal(decode_mask(rec["mask"]), decode_mask(ref[key]["mask"]))
        assert rec["status"] == ref[key]["status"]
    assert not list((out / "records").glob(".tmp-*")), "partial shards are cleaned up"


def _reference_run(manifest, out):
    cfg = load_config(None, {"detector": {"backend": "gt"}, "segmenter": {"backend": "gt"},
                             "grasp": {"backend": "none"}, "run": {"progress": False}})
    label(manifest, out, cfg)
    return out
