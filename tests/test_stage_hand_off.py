"""What the stages of one actor hand each other instead of redoing it (docs/scale.md, Throughput): the decode
cache (one batch's files, read-only when shared), the masks segment encoded (quality reads them back
without a decode), the quality signals measured on the masks' window, the isolation snapshot. Each
shortcut gives exactly what the long way gives."""

from __future__ import annotations

import copy
from collections import Counter
from functools import partial
from types import SimpleNamespace

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from manifests.io import read_manifest
from pipeline.actors import named_actor_class
from pipeline.build import build_stage, stage_names
from pipeline.config import load_config
from pipeline.todo import PART_COLUMN, write_todo
from schemas.record import RECORD_SCHEMA
from schemas.rle import decode_mask, encode_mask, forget_masks, mask_bounds
from stages.base import plain_copy
from stages.quality.score import box_area, components, read_signals, rle_window
from stages.segment.base import OBJECT_PART, PartRequest, any_in_box, box_mask, cleared_outside, clip_to_box, within_box
from stages.segment.gt import GroundTruthSegmenter
from stages.segment.stage import _inside_box
from storage import datafiles
from storage.errors import InputError
from storage.keys import KeySet
from tests.helpers.umd_data import make_umd


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    folder = tmp_path_factory.mktemp("handoff")
    _, manifest = make_umd(folder, scenes=6, seed=3)
    return folder, read_manifest(manifest)


def _actor(config, out, names, **kwargs):
    return named_actor_class(names)([partial(build_stage, n, config, out, None) for n in names], **kwargs)


def _without_timing(table: pa.Table) -> list[dict]:
    rows = table.drop_columns(["stage_ms"]).to_pylist()
    return sorted(rows, key=lambda r: (r["item_id"], r["task"]))


def test_fused_stages_make_the_records_that_separate_actors_make(corpus, tmp_path):
    """One actor running every stage (decode cache and masks handed over) against one actor per stage,
    with the batch going through Arrow in between and the cache emptied: the same records, column for
    column (stage times aside)."""
    _, manifest = corpus
    config = load_config(overrides={"grasp": {"backend": "none"}})
    names = stage_names(config)
    fused = _actor(config, tmp_path, names)(manifest)
    table = manifest
    for name in names:
        datafiles.clear_cache()
        forget_masks()
        table = _actor(config, tmp_path, [name])(table)
    tasks = sum(len(t) for t in manifest.column("tasks").to_pylist())
    assert len(fused) == tasks and set(fused.column("status").to_pylist()) == {"pending"}
    assert fused.column("quality").null_count == 0 and fused.column("object_mask").null_count == 0
    assert _without_timing(fused) == _without_timing(table)


def test_the_first_group_reads_its_part_files_a_batch_at_a_time(corpus, tmp_path):
    """The plan hands the first stage group part paths (pipeline/plan.py): its actor reads each part and
    labels it `batch_size` rows at a time, and those batches make the records that labelling the rows
    themselves makes."""
    _, manifest = corpus
    config = load_config(overrides={"grasp": {"backend": "none"}})
    names = stage_names(config)
    todo = write_todo(tmp_path / "out", _written_manifest(manifest, tmp_path), rows=len(manifest), done=KeySet(),
                      batch_size=8, workers=1)
    assert len(todo.parts) == 1 and len(manifest) > 4  # one part of 6 rows, read in batches of 4 and 2
    actor = _actor(config, tmp_path, names, batch_size=4)
    batches = list(actor(pa.table({PART_COLUMN: todo.parts})))
    assert [len(set(b.column("item_id").to_pylist())) for b in batches] == [4, len(manifest) - 4]
    assert _without_timing(pa.concat_tables(batches)) == _without_timing(_actor(config, tmp_path, names)(manifest))
    assert PART_COLUMN not in RECORD_SCHEMA.names and PART_COLUMN not in manifest.column_names


def _written_manifest(table: pa.Table, folder) -> str:
    path = folder / "manifest.parquet"
    pq.write_table(table, path)
    return str(path)


def test_an_actor_decodes_and_locates_each_file_once_a_batch_and_keeps_none_after(corpus, tmp_path, monkeypatch):
    _, manifest = corpus
    config = load_config(overrides={"grasp": {"backend": "none"}})
    actor = _actor(config, tmp_path, stage_names(config))
    decoded, located = Counter(), Counter()
    for name in ("_decode_rgb", "_decode_label"):
        real = getattr(datafiles, name)
        monkeypatch.setattr(datafiles, name, lambda p, real=real: (decoded.update([str(p)]), real(p))[1])
    real_located = datafiles._located
    monkeypatch.setattr(datafiles, "_located", lambda p, what: (located.update([p]), real_located(p, what))[1])
    batch = manifest.slice(0, 4)
    records = actor(batch)
    assert len(records) == sum(len(t) for t in batch.column("tasks").to_pylist())
    files = [*batch.column("rgb_path").to_pylist(), *batch.column("label_path").to_pylist()]
    assert dict(decoded) == dict.fromkeys(files, 1)  # every stage reads them; each decoded once
    assert set(located.values()) == {1} and len(located) == 3 * 4  # rgb, label and depth: one stat each
    assert datafiles.cache_stats() == (0, 0)  # nothing kept past the batch
    actor(manifest.slice(0, 1))
    assert decoded[files[0]] == 2  # the next batch decodes again: no batch reads another's
    forget_masks()


def test_the_decode_cache_shares_a_read_only_array_or_gives_a_copy(corpus):
    _, manifest = corpus
    row = manifest.slice(0, 1).to_pylist()[0]
    datafiles.clear_cache()
    shared = datafiles.load_label(row["label_path"], copy=False)
    again = datafiles.load_label(row["label_path"], copy=False)
    assert again is shared and not shared.flags.writeable
    with pytest.raises(ValueError):
        shared[0, 0] = 1  # a reader cannot change what the others read
    own = datafiles.load_label(row["label_path"])
    assert own.flags.writeable and np.array_equal(own, shared)
    own[...] = 0
    assert np.array_equal(datafiles.load_label(row["label_path"]), shared)
    rgb = datafiles.load_rgb(row["rgb_path"], copy=False)
    assert not rgb.flags.writeable and np.array_equal(rgb, datafiles.load_rgb(row["rgb_path"]))
    datafiles.clear_cache()


def test_a_load_names_a_missing_file_or_a_folder(tmp_path):
    with pytest.raises(InputError, match=r"rgb file not found: .*nope\.jpg"):
        datafiles.load_rgb(str(tmp_path / "nope.jpg"))
    with pytest.raises(InputError, match=r"label file not found: "):
        datafiles.load_label(str(tmp_path))
    with pytest.raises(InputError, match="no depth path"):
        datafiles.load_depth(None)


def _random_masks(rng, n=300):
    for _ in range(n):
        h, w = (int(v) for v in rng.integers(1, 30, 2))
        masks = []
        for _ in range(3):
            m = np.zeros((h, w), bool)
            for _ in range(int(rng.integers(0, 4))):
                y, x = int(rng.integers(0, h)), int(rng.integers(0, w))
                m[y : y + int(rng.integers(1, 6)), x : x + int(rng.integers(1, 6))] = True
            masks.append(m)
        box = tuple(float(v) for v in (rng.uniform(-3, w), rng.uniform(-3, h),
                                       rng.uniform(0, w + 3), rng.uniform(0, h + 3)))
        yield masks, box


def test_within_box_is_clip_to_box_and_copies_only_what_it_must():
    rng = np.random.default_rng(0)
    kept = empty = 0
    for (mask, _, _), box in _random_masks(rng):
        got, want = within_box(mask, box), clip_to_box(mask, box)
        assert any_in_box(want, box) == bool(want.any())
        if not want.any():
            assert got is None  # nothing inside the box: no mask, and the caller need not look again
            assert within_box(want, box, cleared=True) is None
            empty += 1
            continue
        assert got.dtype == bool and np.array_equal(got, want)
        # The segmenter's word that it cleared the mask outside the box (PartMask.cleared): the same answer
        # from the box's window alone.
        told = within_box(want.copy(), box, cleared=True)
        assert told is not None and np.array_equal(told, want)
        if got is mask:
            kept += 1
            assert np.array_equal(mask, want)  # only a mask already inside its box is passed on as it is
    assert kept > 0 and empty > 0
    soft = np.full((4, 4), 0.9, np.float32)  # not a bool mask: always clipped into a new bool array
    assert within_box(soft, (0, 0, 4, 4)).dtype == bool
    assert within_box(soft, (5, 5, 9, 9)) is None  # a box outside the image holds nothing


def test_the_gt_segmenters_cleared_masks_have_nothing_outside_their_box(corpus):
    """The gt segmenter says its masks are cleared outside the request's box (PartMask.cleared), so the
    segment stage reads only the box's window of them: that must be true of every mask it gives."""
    _, table = corpus
    requests = []
    for row in table.to_pylist():
        label = datafiles.load_label(row["label_path"])
        h, w = label.shape
        for box in ((0.0, 0.0, w / 2, h / 2), (w / 3, h / 4, w - 2.5, h - 1.5), (-4.0, -4.0, w + 4.0, h + 4.0)):
            image = np.zeros((h, w, 3), np.uint8)
            for part in (OBJECT_PART, "handle"):
                requests.append(PartRequest(image, "object", part, box, row["tasks"][0], row))
    answers = GroundTruthSegmenter().segment(requests)
    told = [(req, ans) for req, ans in zip(requests, answers, strict=True) if ans is not None]
    assert len(told) > len(requests) // 2
    for req, ans in told:
        assert ans.cleared and np.array_equal(ans.mask, clip_to_box(ans.mask, req.object_box))


def test_a_plugins_answer_without_cleared_is_checked_over_the_whole_mask():
    mask = np.zeros((10, 12), bool)
    mask[1:4, 1:4] = True  # inside the box
    mask[8, 10] = True  # outside it: a plugin that did not clear its mask
    got = _inside_box(SimpleNamespace(mask=mask, score=0.5), (0.0, 0.0, 6.0, 6.0))  # no `cleared` attribute
    assert np.array_equal(got, clip_to_box(mask, (0.0, 0.0, 6.0, 6.0))) and not got[8, 10]
    assert _inside_box(None, (0.0, 0.0, 6.0, 6.0)) is None


def test_cleared_outside_is_clip_to_box_in_place():
    rng = np.random.default_rng(3)
    boxes = [(-5.0, -5.0, 100.0, 100.0), (2.5, 1.2, 7.7, 9.9), (30.0, 30.0, 40.0, 40.0), (5.0, 5.0, 5.0, 9.0)]
    for (mask, _, _), box in [*_random_masks(rng), *(((rng.random((20, 24)) < 0.5, None, None), b) for b in boxes)]:
        want = clip_to_box(mask, box)
        mine = mask.copy()
        got = cleared_outside(mine, box)
        assert got is mine and np.array_equal(got, want)


def _whole_image_signals(mask, obj, box, cross):
    """The signals as they were measured before the window: on the whole image."""
    part = int(mask.sum())
    union = int(np.logical_or(mask, obj).sum())
    cross_union = int(np.logical_or(mask, cross).sum())
    return dict(
        part_px=part, components=components(mask)[0], largest_share=components(mask)[1],
        box_share=part / int(box_mask(mask.shape, box).sum()) if int(box_mask(mask.shape, box).sum()) else None,
        inside_share=float(np.logical_and(mask, obj).sum()) / part if part else 0.0,
        object_iou=int(np.logical_and(mask, obj).sum()) / union if union else 0.0,
        cross_iou=int(np.logical_and(mask, cross).sum()) / cross_union if cross_union else 0.0,
    )


def test_signals_on_the_masks_window_are_the_whole_images():
    rng = np.random.default_rng(1)
    for (mask, obj, cross), box in _random_masks(rng):
        want = _whole_image_signals(mask, obj, box, cross)
        assert box_area(mask.shape, box) == int(box_mask(mask.shape, box).sum())
        found = read_signals(mask, obj, box, cross_mask=cross)  # the window found from the pixels
        for key, value in want.items():
            assert getattr(found, key) == value, key
        given = read_signals(mask, obj, box, window=rle_window([encode_mask(mask), encode_mask(obj)]))
        for key, value in want.items():
            if key != "cross_iou":
                assert getattr(given, key) == value, key


def test_mask_bounds_from_the_rle_are_the_pixels_bounds():
    rng = np.random.default_rng(2)
    for (mask, _, _), _ in _random_masks(rng):
        ys, xs = np.nonzero(mask)
        want = (int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1) if len(xs) else None
        assert mask_bounds(encode_mask(mask)) == want


def test_a_kept_mask_is_handed_back_read_only_and_equal_to_its_decode():
    forget_masks()
    mask = np.zeros((40, 50), bool)
    mask[5:20, 10:30] = True
    rle = encode_mask(mask, keep=True)
    assert encode_mask(mask) == rle  # keeping changes nothing in the encoding
    handed = decode_mask(rle, shared=True)
    assert not handed.flags.writeable and np.array_equal(handed, mask)
    decoded = decode_mask(rle)
    assert decoded is not handed and decoded.flags.writeable and decoded.dtype == bool
    assert np.array_equal(decoded, mask)
    other = encode_mask(~mask)  # not kept: decoded
    assert np.array_equal(decode_mask(other, shared=True), ~mask)
    forget_masks()
    assert decode_mask(rle, shared=True) is not handed


def test_plain_copy_is_a_deep_copy():
    arr = np.arange(4)
    row = {"a": [1, {"b": [2.0, "x", None]}], "t": (1, [2]), "arr": arr, "s": "s", "n": None}
    got = plain_copy(row)
    assert got == copy.deepcopy(row) | {"arr": got["arr"]} and np.array_equal(got["arr"], arr)
    got["a"][1]["b"].append(3)
    got["t"][1].append(3)
    got["arr"][0] = 9
    assert row["a"][1]["b"] == [2.0, "x", None] and row["t"][1] == [2] and arr[0] == 0


def test_an_actor_sizes_opencvs_threads_to_its_cpus(monkeypatch):
    import cv2

    from pipeline.actors import opencv_threads_as_omp

    before = cv2.getNumThreads()
    try:
        monkeypatch.setenv("OMP_NUM_THREADS", "1")  # what Ray gives a one-CPU worker
        opencv_threads_as_omp()
        assert cv2.getNumThreads() == 1
        cv2.setNumThreads(3)
        monkeypatch.setenv("OMP_NUM_THREADS", "lots")  # not a count: OpenCV's own choice stays
        opencv_threads_as_omp()
        assert cv2.getNumThreads() == 3
    finally:
        cv2.setNumThreads(before)
