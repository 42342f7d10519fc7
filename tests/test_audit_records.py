"""A small run written by hand (real images, masks and grasps) for the audit and COCO export tests,
and the tests of reading a run and sampling it."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from cache.store import PromptStore, make_request, new_entry
from schemas.record import QUALITY_STRUCT, new_record, records_table
from schemas.rle import decode_mask, encode_mask
from storage.errors import RunError
from storage.run_folder import load_run_json
from storage.run_folder import read_records as load_records
from tools.audit.sample import sample_indices

H, W = 120, 160


def _scene(i: int) -> tuple[np.ndarray, dict[str, np.ndarray], list[float]]:
    """An RGB image of a 'mug' (body + handle) and its part masks; the body's box."""
    rng = np.random.default_rng(i)
    img = np.full((H, W, 3), rng.integers(150, 230, 3), np.uint8)
    x0, y0 = 30 + 3 * i, 25 + 2 * (i % 4)
    body = np.zeros((H, W), np.uint8)
    cv2.rectangle(body, (x0, y0), (x0 + 50, y0 + 60), 1, -1)
    handle = np.zeros((H, W), np.uint8)
    cv2.ellipse(handle, (x0 + 58, y0 + 30), (12, 18), 0, 0, 360, 1, 6)
    handle[body > 0] = 0
    img[body > 0] = (200, 60, 40)
    img[handle > 0] = (40, 60, 200)
    box = [float(x0), float(y0), float(x0 + 72), float(y0 + 61)]
    return img, {"body": body > 0, "handle": handle > 0}, box


def _grasp(mask: np.ndarray, score: float) -> dict[str, Any]:
    ys, xs = np.nonzero(mask)
    cy, cx = float(ys.mean()), float(xs.mean())
    row = xs[ys == int(round(cy))]
    width_px = float(row.max() - row.min() + 1) if row.size else 10.0
    z = 0.6
    return {
        "score": score,
        "width": width_px * z / 570.3,
        "height": 0.02,
        "depth": 0.02,
        "rotation": [0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0],
        "translation": [0.01, 0.02, z],
        "contact_points": [0.0, 0.02, z, 0.02, 0.02, z],
        "center_px": [cx, cy],
        "angle": 0.0 if score > 0.5 else math.pi / 4,
        "width_px": width_px,
        "min_friction": 1.1 - score,
        "pick": {"x": 0.01, "y": 0.02, "z": z, "yaw": 0.0},
    }


def _entries(task: str) -> list[dict[str, Any]]:
    """The prompt-store entries (object question, part question) a grounder would have stored for a task."""
    ask_obj = f"Your task is to {task}. Which of these objects can do this task: mug, bowl"
    ask_part = f"Your task is to {task}. Which part of the mug can do this task?"
    part = "handle" if task == "grasp" else "inner_body"
    out = []
    for kind, ask, answer, names in (
        ("objects", ask_obj, "Objects: mug\nReason: it has a handle", ["mug"]),
        ("part", ask_part, f"Part: {part}\nReason: the {part} is the place", [part]),
    ):
        req = make_request("gpt-test", [{"role": "user", "content": ask}], {"temperature": 0}, None, "v1")
        out.append(
            new_entry(req, kind, {"task": task}, answer, names, "it is the place", {"prompt_tokens": 40})
        )
    return out


def write_run(root: Path, n_images: int = 6, store: bool = False) -> tuple[Path, list[dict[str, Any]]]:
    """A run directory root/out with records in two shards, run.json and the images; returns (out, rows).

    With `store`, OUT/prompt-store holds the entries of the records' prompt keys.
    """
    img_dir, out = root / "images", root / "out"
    img_dir.mkdir(parents=True)
    (out / "records").mkdir(parents=True)
    entries = {task: _entries(task) for task in ("grasp", "contain")}
    if store:
        ps = PromptStore(out / "prompt-store")
        for task_entries in entries.values():
            for e in task_entries:
                ps.put(e)
        ps.close()
    rows: list[dict[str, Any]] = []
    for i in range(n_images):
        img, masks, box = _scene(i)
        rgb_path = img_dir / f"mug_{i:02d}_rgb.png"
        cv2.imwrite(str(rgb_path), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        item = {
            "item_id": f"tools/mug_{i:02d}/mug_{i:02d}_0000000{i}",
            "source": "umd",
            "rgb_path": str(rgb_path) if i != n_images - 1 else str(img_dir / "missing_rgb.png"),
            "objects": ["mug", "bowl"],
            "image_width": W,
            "image_height": H,
        }
        if i % 2 == 0:  # AGD20K-style ground truth (a 0-255 png): the handle, shifted by 2 px
            gt_path = img_dir / f"mug_{i:02d}_gt.png"
            cv2.imwrite(str(gt_path), np.roll(masks["handle"], 2, axis=1).astype(np.uint8) * 255)
            item["label_path"] = str(gt_path)
        det = {"label": "mug", "score": 0.9, "box": box}
        other = {"label": "bowl", "score": 0.6, "box": [2.0, 2.0, 20.0, 30.0]}
        for task, part, names in (
            ("grasp", "handle", ["handle"]),
            ("contain", "body", ["inner_body", "body"]),
        ):
            rec = new_record(item, task)
            rec.update(
                detections=[det, other],
                stage_ms={"detect": 5.0 + i, "ground": 1.0, "segment": 7.0, "grasp": 3.0},
            )
            rec["grounding_source"] = "table:builtin (hand-written)"
            rec["backends"] = {
                "detector": "gt",
                "segmenter": "gt",
                "grounding": "table:builtin",
                "grasp": "antipodal",
            }
            rec["prompt_keys"] = [e["key"] for e in entries[task]]
            kind = (i + (task == "contain")) % 5
            if i == n_images - 1:
                rec.update(status="bad_input", error=f"rgb file not found: {item['rgb_path']}")
            elif kind == 4:
                rec.update(
                    status="no_object", error="the grounder chose none of: mug, bowl", object_candidates=[]
                )
            else:
                rec.update(
                    object_candidates=["mug"],
                    object_label="mug",
                    object_score=0.9,
                    object_box=box,
                    object_reason=f"a mug can {task} <things> & more",
                )
                rec["parts_tried"] = names
                rec["part_reasons"] = [f"the {n} is where you {task}" for n in names]
                if kind == 3:
                    rec.update(status="no_part", error="no mask for: " + ", ".join(names), part_round=-1)
                else:
                    rec.update(part=part, part_reason=rec["part_reasons"][-1], part_round=len(names) - 1)
                    rec["mask"] = encode_mask(masks[part])
                    rec["mask_score"] = 0.8
                    if kind == 2:
                        rec.update(status="no_grasp", error="no antipodal pair on the mask")
                    else:
                        rec["grasps"] = [_grasp(masks[part], 0.9), _grasp(masks[part], 0.4)]
                        rec.update(status="ok", grasp_frame="camera")
            rows.append(rec)
    half = len(rows) // 2
    pq.write_table(records_table(rows[:half]), out / "records" / "shard-0.parquet")
    pq.write_table(records_table(rows[half:]), out / "records" / "shard-1.parquet")
    statuses: dict[str, int] = {}
    for r in rows:
        statuses[r["status"]] = statuses.get(r["status"], 0) + 1
    run = {
        "records": len(rows),
        "records_by_status": statuses,
        "items_per_s": 3.5,
        "grounding": {"llm_requests": 4, "store_hits": 20, "tokens": {"prompt": 812, "completion": 96}},
        "config": {"detector": {"backend": "gt"}, "grounding": {"backend": "table:builtin"}},
        "versions": {"oval-prompt": "0.1.0"},
    }
    (out / "run.json").write_text(json.dumps(run), encoding="utf-8")
    return out, rows


def test_load_records_merges_shards(tmp_path: Path) -> None:
    out, rows = write_run(tmp_path)
    table = load_records(out)
    assert table.num_rows == len(rows)
    got = {(r["item_id"], r["task"]): r for r in table.to_pylist()}
    for rec in rows:
        back = got[(rec["item_id"], rec["task"])]
        assert back["status"] == rec["status"]
        if rec["mask"] is not None:
            assert np.array_equal(decode_mask(back["mask"]), decode_mask(rec["mask"]))
    # A shard being written (a dot-file) is not read.
    (out / "records" / ".tmp-shard-2.parquet").write_bytes(b"partial")
    assert load_records(out).num_rows == len(rows)
    sliced = load_records(out, ["item_id", "task", "not_a_column"])
    assert sliced.column_names == ["item_id", "task", "not_a_column"]
    assert sliced.column("not_a_column").null_count == len(rows)
    assert load_run_json(out)["grounding"]["llm_requests"] == 4


def test_run_errors_name_the_path(tmp_path: Path) -> None:
    with pytest.raises(RunError, match="not found"):
        load_records(tmp_path / "nope")
    with pytest.raises(RunError, match="no records/ directory"):
        load_records(tmp_path)
    (tmp_path / "records").mkdir()
    with pytest.raises(RunError, match="no .parquet"):
        load_records(tmp_path)
    bad = tmp_path / "records" / "shard-0.parquet"
    bad.write_bytes(b"not parquet")
    with pytest.raises(RunError, match="shard-0.parquet"):
        load_records(tmp_path)
    (tmp_path / "run.json").write_text("{broken", encoding="utf-8")
    with pytest.raises(RunError, match="run.json"):
        load_run_json(tmp_path)


def test_sampling_is_deterministic_and_nested() -> None:
    ids = [f"item/{i:04d}" for i in range(500)]
    tasks = ["grasp" if i % 2 else "cut" for i in range(500)]
    a = sample_indices(ids, tasks, 40)
    assert len(a) == 40 and a == sorted(a)
    assert a == sample_indices(ids, tasks, 40)
    assert set(a) <= set(sample_indices(ids, tasks, 80))
    # A record's membership depends on its own key only: shuffling the input keeps the same records.
    perm = np.random.default_rng(0).permutation(500)
    b = sample_indices([ids[i] for i in perm], [tasks[i] for i in perm], 40)
    assert {(ids[perm[i]], tasks[perm[i]]) for i in b} == {(ids[i], tasks[i]) for i in a}
    assert sample_indices(ids, tasks, None) == list(range(500))
    assert sample_indices(ids, tasks, 1000) == list(range(500))
    with pytest.raises(ValueError, match=">= 0"):
        sample_indices(ids, tasks, -1)


FLAG_CYCLE = (["whole_object"], [], ["tiny_part", "fragmented"], ["reprompted"], [])


def with_quality(out: Path) -> list[dict[str, Any]]:
    """Rewrite the run's shards with a `quality` struct {score, flags} per record (the column the quality
    stage adds); returns the records. Scores are distinct, so the worst-first order is known."""
    table = load_records(out)
    rows = table.to_pylist()
    for i, rec in enumerate(rows):
        rec["quality"] = {"score": round(((i * 7) % len(rows)) / len(rows), 4), "flags": FLAG_CYCLE[i % 5]}
    quality = pa.array([r["quality"] for r in rows], QUALITY_STRUCT)  # the signals stay null
    for shard in (out / "records").glob("*.parquet"):
        shard.unlink()
    if "quality" in table.column_names:  # the record schema has the column (null until the quality stage)
        table = table.set_column(table.column_names.index("quality"), "quality", quality)
    else:
        table = table.append_column("quality", quality)
    pq.write_table(table, out / "records" / "shard-q.parquet")
    return rows
