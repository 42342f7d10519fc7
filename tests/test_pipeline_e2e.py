"""End to end through local Ray: synth -> manifest -> label with the offline backends."""

from __future__ import annotations

import json
from collections import Counter

import numpy as np
import pyarrow.parquet as pq
import pytest

from manifests.io import read_manifest
from pipeline.config import load_config
from pipeline.run import RunError, label
from schemas.record import RECORD_SCHEMA
from schemas.rle import decode_mask
from storage.run_folder import read_records
from tests.helpers.umd_data import by_key, gt_mask, make_umd

OFFLINE = {"detector": {"backend": "gt"}, "segmenter": {"backend": "gt"}, "grounding": {"backend": "table:builtin"},
           "grasp": {"backend": "none"}, "run": {"batch_size": 4, "progress": False}}


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    return make_umd(tmp_path_factory.mktemp("umd"), scenes=12, seed=3)


@pytest.fixture(scope="module")
def labelled(corpus, ray_local, tmp_path_factory):
    _, manifest = corpus
    out = tmp_path_factory.mktemp("run") / "out"
    summary = label(manifest, out, load_config(None, OFFLINE))
    return out, summary


def test_every_item_and_task_gets_one_record(corpus, labelled):
    _, manifest = corpus
    out, summary = labelled
    items = read_manifest(manifest)
    expected = {(i, t) for i, ts in zip(items["item_id"].to_pylist(), items["tasks"].to_pylist(), strict=True)
                for t in ts}
    records = read_records(out)
    keys = list(zip(records["item_id"].to_pylist(), records["task"].to_pylist(), strict=True))
    assert len(keys) == len(set(keys)) == len(expected)
    assert set(keys) == expected
    assert summary["records"]["records"] == len(expected)
    assert summary["records"]["by_status"] == {"ok": len(expected)}


def test_masks_decode_to_exactly_the_ground_truth(labelled):
    out, _ = labelled
    for rec in read_records(out).to_pylist():
        mask = decode_mask(rec["mask"])
        np.testing.assert_array_equal(mask, gt_mask(rec["label_path"], rec["task"]))
        assert rec["part"] == rec["parts_tried"][-1] and rec["part_round"] == 0
        assert rec["object_label"] == rec["objects"][0]
        assert "hand-written" in rec["grounding_source"]
        assert rec["backends"]["detector"] == "gt" and rec["backends"]["grasp"] == "none"
        assert rec["image_width"] == 640 and rec["image_height"] == 480
        assert rec["stage_ms"]["detect"] > 0 and rec["stage_ms"]["segment"] > 0
        info = json.loads(rec["backend_info"])
        assert {"detector", "grounding", "segmenter"} <= set(info)


def test_shards_have_the_record_schema_and_run_json_the_config(labelled):
    out, summary = labelled
    for shard in (out / "records").glob("shard-*.parquet"):
        assert pq.read_schema(shard).equals(RECORD_SCHEMA, check_metadata=False)
    run = json.loads((out / "run.json").read_text())
    assert run["config"]["segmenter"]["backend"] == "gt"
    assert run["versions"]["ray"] and run["versions"]["pyarrow"]
    assert "git_revision" in run and run["this_run"]["items_per_s"] > 0
    assert run["records"] == summary["records"]


def test_non_empty_out_without_resume_is_refused(corpus, labelled):
    _, manifest = corpus
    out, _ = labelled
    before = sorted(p.name for p in (out / "records").iterdir())
    with pytest.raises(RunError, match="not empty"):
        label(manifest, out, load_config(None, OFFLINE))
    assert sorted(p.name for p in (out / "records").iterdir()) == before


def test_resume_of_a_finished_run_writes_nothing(corpus, labelled):
    _, manifest = corpus
    out, _ = labelled
    before = len(read_records(out))
    summary = label(manifest, out, load_config(None, OFFLINE), resume=True)
    assert summary["this_run"]["records_written"] == 0
    assert len(read_records(out)) == before


def test_limit_and_resume_add_only_the_missing_records(corpus, ray_local, tmp_path):
    _, manifest = corpus
    out = tmp_path / "out"
    first = label(manifest, out, load_config(None, {**OFFLINE, "run": {**OFFLINE["run"], "limit": 5}}))
    assert first["records"]["items"] == 5
    label(manifest, out, load_config(None, OFFLINE), resume=True)
    records = read_records(out)
    keys = Counter(zip(records["item_id"].to_pylist(), records["task"].to_pylist(), strict=True))
    assert max(keys.values()) == 1
    assert len(set(records["item_id"].to_pylist())) == 12


def test_ablation_vlm_only_records_no_llm(corpus, ray_local, tmp_path):
    _, manifest = corpus
    cfg = load_config(None, {**OFFLINE, "grounding": {"backend": "table:builtin", "mode": "vlm_only"},
                             "run": {**OFFLINE["run"], "limit": 2}})
    label(manifest, tmp_path / "out", cfg)
    for rec in read_records(tmp_path / "out").to_pylist():
        assert rec["parts_tried"] == [rec["task"]]
        assert rec["grounding_source"] == "none (vlm_only)"
        assert rec["prompt_keys"] == []


def test_records_round_trip(labelled):
    out, _ = labelled
    table = read_records(out)
    assert by_key(table)  # keys are unique and well-formed
    assert table.schema.equals(RECORD_SCHEMA, check_metadata=False)


def test_resume_with_other_backends_is_refused(corpus, labelled):
    _, manifest = corpus
    out, _ = labelled
    other = load_config(None, {**OFFLINE, "grounding": {"backend": "table:builtin", "mode": "vlm_only"}})
    with pytest.raises(RunError, match=r"--resume with other backends .*grounding"):
        label(manifest, out, other, resume=True)


def test_a_second_run_on_the_same_out_is_refused_while_one_writes(corpus, labelled):
    import fcntl

    _, manifest = corpus
    out, _ = labelled
    with open(out / ".lock", "w") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        with pytest.raises(RunError, match="another `oval label` is writing"):
            label(manifest, out, load_config(None, OFFLINE), resume=True)


def test_stage_groups_in_their_own_actor_pools_make_the_same_records(corpus, labelled, ray_local, tmp_path):
    """A section with its own batch_size gets its own actor pool (pipeline/plan.py:stage_groups): the first
    group reads the part files and hands records on, the second writes the shards; the records are those
    of the one-group run."""
    from pipeline.build import validate_backends
    from pipeline.plan import stage_groups

    _, manifest = corpus
    config = load_config(None, {**OFFLINE, "segmenter": {"backend": "gt", "batch_size": 3}})
    names = ["detect", "ground", "segment", "quality"]
    assert stage_groups(names, validate_backends(config, tmp_path), True, frozenset({"segment"})) == [
        ["detect", "ground"], ["segment", "quality"]]
    label(manifest, tmp_path / "out", config)

    def records(out):
        table = read_records(out).drop_columns(["stage_ms", "backend_info"])
        return sorted(table.to_pylist(), key=lambda r: (r["item_id"], r["task"]))

    assert records(tmp_path / "out") == records(labelled[0])
