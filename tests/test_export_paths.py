"""Export file names (bounded, collision-checked before writing) and the atomic output folder."""

from __future__ import annotations

import numpy as np
import pyarrow.parquet as pq
import pytest
from test_export_grasp import make_grasp

from schemas.record import new_record, records_table
from storage.atomic import EXPORT_MARKER, atomic_folder
from storage.errors import RunError
from storage.paths import MAX_COMPONENT, bounded, check_plan, raw_id_parts, record_path
from tools.export.contact_graspnet import export_contact_graspnet
from tools.export.graspnet import export_graspnet


def _run(tmp_path, specs):
    rng = np.random.default_rng(1)
    rows = []
    for item_id, task in specs:
        rec = new_record({"item_id": item_id, "rgb_path": f"/data/{item_id[:20]}.jpg"}, task)
        rec.update(object_label="mug", grasps=[make_grasp(rng, 0)], status="ok")
        rows.append(rec)
    run = tmp_path / "run"
    (run / "records").mkdir(parents=True)
    pq.write_table(records_table(rows), run / "records" / "shard-0.parquet")
    return run


def test_a_300_character_component_is_shortened_with_a_hash(tmp_path):
    long_a = "a" * 300
    long_b = "a" * 299 + "b"  # same head: the hash keeps them apart
    specs = [(f"tools/{long_a}", "grasp"), (f"tools/{long_b}", "grasp"), ("x/" + "c" * 300 + "/y", "grasp")]
    run = _run(tmp_path, specs)
    summary = export_graspnet(run, tmp_path / "gn")
    assert summary["files"] == 3
    names = [p.name for p in (tmp_path / "gn").rglob("*.npy")]
    assert len(set(names)) == 3 and all(len(n) <= MAX_COMPONENT for n in names)
    assert all(len(p.name) <= MAX_COMPONENT for p in (tmp_path / "gn").rglob("*"))
    assert all(n.endswith("__grasp.npy") or n.endswith(".npy") for n in names)


def test_bounded_keeps_short_names_and_suffixes():
    assert bounded("mug_01__grasp.npy") == "mug_01__grasp.npy"
    b = bounded("z" * 300 + ".png", keep_suffix=".png")
    assert len(b) == MAX_COMPONENT and b.endswith(".png")
    assert bounded("é" * 200).encode("utf-8").__len__() <= MAX_COMPONENT  # bytes, not characters


def test_names_never_collide_with_the_exports_own_files(tmp_path):
    with pytest.raises(RunError, match="objects.json"):
        check_plan([("objects.json", "record (objects, x)")], ("index.jsonl", "objects.json"))
    with pytest.raises(RunError, match="needs 'index.jsonl' as a folder"):
        check_plan([("index.jsonl/a.png", "record (index.jsonl, a)")], ("index.jsonl",))
    # a record stem never ends in .jsonl: the export's own names stay free
    assert record_path("index", "x", ".npy") == "index__x.npy"


def test_file_where_another_record_needs_a_folder():
    with pytest.raises(RunError, match="needs 'a__t.npy' as a folder"):
        check_plan([("a__t.npy", "r1"), ("a__t.npy/b__t.npy", "r2")])
    with pytest.raises(RunError, match="which r1 needs as a folder"):
        check_plan([("a/b.png", "r1"), ("a", "r2")])


def test_a_collision_is_found_before_anything_is_written(tmp_path):
    # "cup:hold" and "cup_hold" both become cup_hold__hold.npy
    run = _run(tmp_path, [("s/cup:hold", "hold"), ("s/cup_hold", "hold"), ("a/b", "grasp")])
    with pytest.raises(RunError, match="same file"):
        export_contact_graspnet(run, tmp_path / "cgn")
    assert not (tmp_path / "cgn").exists()
    assert [p.name for p in tmp_path.iterdir()] == ["run"]  # no temp folder left either


def test_a_failed_export_leaves_no_partial_output_and_keeps_the_previous(tmp_path, monkeypatch):
    run = _run(tmp_path, [("a/b", "grasp"), ("a/c", "grasp")])
    export_graspnet(run, tmp_path / "gn")
    before = sorted(str(p.relative_to(tmp_path / "gn")) for p in (tmp_path / "gn").rglob("*"))
    import tools.export.graspnet as gn

    calls = []

    def failing(grasps, oid, score):
        calls.append(1)
        if len(calls) == 2:
            raise OSError("disk full")
        return np.zeros((1, 17), np.float32)

    monkeypatch.setattr(gn, "graspnet_array", failing)
    with pytest.raises(OSError, match="disk full"):
        export_graspnet(run, tmp_path / "gn")
    after = sorted(str(p.relative_to(tmp_path / "gn")) for p in (tmp_path / "gn").rglob("*"))
    assert after == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["gn", "run"]


def test_atomic_folder_refuses_a_folder_it_did_not_write(tmp_path):
    target = tmp_path / "data"
    target.mkdir()
    (target / "precious.txt").write_text("x")
    with pytest.raises(FileExistsError, match="not an earlier export"):
        with atomic_folder(target) as tmp:
            (tmp / "a").write_text("y")
    assert (target / "precious.txt").read_text() == "x" and not (target / "a").exists()
    (tmp_path / "file").write_text("x")
    with pytest.raises(FileExistsError, match="not a folder"):
        with atomic_folder(tmp_path / "file"):
            pass


def test_atomic_folder_replaces_its_own_earlier_output(tmp_path):
    target = tmp_path / "out"
    with atomic_folder(target) as tmp:
        (tmp / "old.txt").write_text("1")
    assert (target / EXPORT_MARKER).is_file()
    with atomic_folder(target) as tmp:
        (tmp / "new.txt").write_text("2")
    assert sorted(p.name for p in target.iterdir()) == sorted([EXPORT_MARKER, "new.txt"])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_export_into_the_run_folder_itself_is_refused(tmp_path):
    run = _run(tmp_path, [("a/b", "grasp")])
    with pytest.raises(FileExistsError):
        export_graspnet(run, run)
    assert (run / "records" / "shard-0.parquet").is_file()


@pytest.mark.parametrize("bad", ["", "/etc/passwd", "a/../b", "../x", "a//b", "a/./b", "a\\b", "a\x00b"])
def test_raw_id_parts_refuse_ids_that_leave_the_folder(bad):
    assert raw_id_parts(bad) is None


def test_raw_id_parts_keep_ordinary_ids():
    assert raw_id_parts("Seen/testset/egocentric/cut/knife/knife_001") == [
        "Seen", "testset", "egocentric", "cut", "knife", "knife_001"
    ]
    assert raw_id_parts("a b/c:d") == ["a b", "c:d"]
