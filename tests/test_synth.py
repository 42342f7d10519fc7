"""The synthetic UMD-layout generator (`oval synth umd`, tools.synth.umd.synth_umd)."""

from __future__ import annotations

import io
import json
import re
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.io import loadmat
from typer.testing import CliRunner

from schemas.vocab import UMD_CATEGORIES, UMD_INTRINSICS, UMD_SIZE
from storage.datafiles import load_depth, load_label, load_rgb
from tools.synth.camera import camera_dirs, look_at, umd_camera
from tools.synth.render import Light, Table, render
from tools.synth.shapes import build_tool
from tools.synth.umd import FrameJob, build_instance, plan, render_job, resolve_categories, splits, synth_umd
from tools.synth.writer import mat_bytes

NAMED = ["mug", "cup", "bowl", "knife", "spoon", "hammer", "turner", "trowel"]
SUFFIXES = ("rgb.jpg", "depth.png", "label.mat", "label_rank.mat")


@pytest.fixture(scope="module")
def small(tmp_path_factory) -> tuple[Path, list[Path]]:
    out = tmp_path_factory.mktemp("synth") / "umd"
    return out, synth_umd(out, 6, seed=0, categories=NAMED)


def _meta(out: Path) -> dict[str, dict]:
    rows = [json.loads(line) for line in (out / "synth_meta.jsonl").read_text().splitlines()]
    return {r["rgb"]: r for r in rows}


def _files(out: Path) -> dict[str, bytes]:
    return {p.relative_to(out).as_posix(): p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()}


def test_layout_and_file_names(small):
    out, rgbs = small
    assert len(rgbs) == 6
    # round robin: six frames, six different categories (canonical order), instances alternating
    assert [p.parent.name for p in rgbs] == ["bowl_01", "cup_02", "hammer_01", "knife_02", "mug_01", "spoon_02"]
    pattern = re.compile(r"^([a-z]+)_(\d{2})_(\d{8})_(rgb\.jpg|depth\.png|label\.mat|label_rank\.mat)$")
    for rgb in rgbs:
        assert rgb.parent.parent == out / "tools"
        assert rgb.name == f"{rgb.parent.name}_00000001_rgb.jpg"  # frames are numbered from 1
        for suffix in SUFFIXES:
            f = rgb.with_name(rgb.name.replace("rgb.jpg", suffix))
            assert f.is_file(), f
            m = pattern.match(f.name)
            assert m and f"{m.group(1)}_{m.group(2)}" == rgb.parent.name
    assert (out / "category_split.txt").is_file() and (out / "novel_split.txt").is_file()
    assert sorted(p.name for p in (out / "tools").iterdir()) == sorted(p.parent.name for p in rgbs)


def test_plan_covers_both_instances_then_next_frame():
    jobs = plan(10, ["knife", "mug"])
    assert [(j.tool_dir, j.frame) for j in jobs[:5]] == [
        ("knife_01", 1), ("mug_02", 1), ("knife_02", 1), ("mug_01", 1), ("knife_01", 2)]
    assert [(j.tool_dir, j.frame) for j in jobs[5:]] == [
        ("mug_02", 2), ("knife_02", 2), ("mug_01", 2), ("knife_01", 3), ("mug_02", 3)]
    with pytest.raises(ValueError, match="scenes"):
        plan(-1, ["mug"])


def test_arrays_shapes_dtypes_and_ids(small):
    out, rgbs = small
    h, w = UMD_SIZE
    for rgb_path in rgbs:
        category = rgb_path.parent.name.rsplit("_", 1)[0]
        rgb = load_rgb(str(rgb_path))  # the project's own readers
        assert rgb.shape == (h, w, 3) and rgb.dtype == np.uint8
        raw_depth = cv2.imread(str(rgb_path).replace("rgb.jpg", "depth.png"), cv2.IMREAD_ANYDEPTH)
        assert raw_depth.shape == (h, w) and raw_depth.dtype == np.uint16
        depth = load_depth(str(rgb_path).replace("rgb.jpg", "depth.png"), (h, w))
        assert 0.3 < float(np.median(depth[depth > 0])) < 1.2  # metres, UMD-like range
        mat = loadmat(str(rgb_path).replace("rgb.jpg", "label.mat"))
        gt = mat["gt_label"]
        assert gt.shape == (h, w) and gt.dtype == np.uint8
        ids = set(np.unique(gt).tolist())
        assert ids <= {0, *UMD_CATEGORIES[category]}, (category, ids)
        assert (gt > 0).sum() > 300  # the tool is in view
        assert np.array_equal(load_label(str(rgb_path).replace("rgb.jpg", "label.mat"), (h, w)), gt)
        rank = loadmat(str(rgb_path).replace("rgb.jpg", "label_rank.mat"))["gt_label"]
        assert rank.shape == (h, w, 7) and rank.dtype == np.uint8
        assert set(np.unique(rank).tolist()) <= {0, 1}
        for k in range(1, 8):
            assert np.array_equal(rank[:, :, k - 1] == 1, gt == k)
        # the image is not flat: the tool differs from the table it lies on
        assert abs(float(rgb[gt > 0].mean()) - float(rgb[gt == 0].mean())) > 2 or rgb[gt > 0].std() > 10


@pytest.mark.parametrize("category", list(UMD_CATEGORIES))
def test_every_category_shows_exactly_its_ids(category):
    rendered, _ = render_job(7, FrameJob(category, 1, 1), depth_noise=False)
    visible = set(np.unique(rendered.label).tolist()) - {0}
    assert visible == set(UMD_CATEGORIES[category])
    tool = build_instance(7, category, 1)
    lo = np.min([p.mesh.vertices.min(axis=0) for p in tool], axis=0)
    hi = np.max([p.mesh.vertices.max(axis=0) for p in tool], axis=0)
    assert abs(lo[2]) < 1e-9 and hi[2] < 0.2  # rests on the table
    assert np.all(np.abs((lo + hi)[:2] / 2) < 1e-9)  # footprint centred
    assert 0.05 < float(np.max(hi[:2] - lo[:2])) < 0.36  # tool-sized, fits the view


def test_build_tool_rejects_unknown_category():
    with pytest.raises(ValueError, match="unknown UMD category 'spork'"):
        build_tool("spork", np.random.default_rng(0))


def test_same_seed_same_bytes_even_at_another_time(tmp_path, monkeypatch):
    a = tmp_path / "a"
    synth_umd(a, 3, seed=5, categories=["mug", "knife", "turner"])
    # MAT headers usually carry the write time (scipy's savemat does): a different clock changes nothing
    monkeypatch.setattr(time, "asctime", lambda *args: "Thu Jan  1 00:00:00 1970")
    b = tmp_path / "b"
    synth_umd(b, 3, seed=5, categories=["mug", "knife", "turner"])
    fa, fb = _files(a), _files(b)
    assert fa.keys() == fb.keys() and len(fa) == 3 * 4 + 3
    for name in fa:
        assert fa[name] == fb[name], name


def test_workers_write_the_same_files(tmp_path):
    synth_umd(tmp_path / "serial", 4, seed=2, categories=["saw", "ladle"])
    synth_umd(tmp_path / "pool", 4, seed=2, categories=["saw", "ladle"], workers=2)
    assert _files(tmp_path / "serial") == _files(tmp_path / "pool")


def test_mat_writer_round_trips_through_scipy():
    rng = np.random.default_rng(0)
    for arr in (rng.integers(0, 8, (5, 7), dtype=np.uint8), rng.integers(0, 2, (4, 3, 7), dtype=np.uint8)):
        data = mat_bytes({"gt_label": arr})
        assert data[:116].rstrip().endswith(b"oval synth umd")
        back = loadmat(io.BytesIO(data))["gt_label"]
        assert back.dtype == np.uint8 and np.array_equal(back, arr)
    with pytest.raises(TypeError, match="uint8"):
        mat_bytes({"gt_label": np.zeros((2, 2))})


def test_different_seeds_differ(tmp_path):
    a = synth_umd(tmp_path / "a", 2, seed=1, categories=["hammer"])
    b = synth_umd(tmp_path / "b", 2, seed=2, categories=["hammer"])
    for pa, pb in zip(a, b, strict=True):
        assert pa.relative_to(tmp_path / "a") == pb.relative_to(tmp_path / "b")
        da = cv2.imread(str(pa).replace("rgb.jpg", "depth.png"), cv2.IMREAD_ANYDEPTH)
        db = cv2.imread(str(pb).replace("rgb.jpg", "depth.png"), cv2.IMREAD_ANYDEPTH)
        assert np.mean(da != db) > 0.5
        la = loadmat(str(pa).replace("rgb.jpg", "label.mat"))["gt_label"]
        lb = loadmat(str(pb).replace("rgb.jpg", "label.mat"))["gt_label"]
        assert not np.array_equal(la, lb)


def test_frame_depends_only_on_seed_dir_and_index(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    synth_umd(a, 4, seed=3, categories=["mug", "spoon"])  # mug_01/1, spoon_02/1, mug_02/1, spoon_01/1
    synth_umd(b, 3, seed=3, categories=["mug"])  # mug_01/1, mug_02/1, mug_01/2
    fa, fb = _files(a / "tools"), _files(b / "tools")
    common = sorted(set(fa) & set(fb))
    assert len(common) == 2 * 4  # mug_01 and mug_02 frame 1, four files each
    for name in common:
        assert fa[name] == fb[name], name
    assert "mug_01/mug_01_00000002_rgb.jpg" in fb


def test_depth_matches_geometry(tmp_path):
    out = tmp_path / "d"
    rgbs = synth_umd(out, 3, seed=11, categories=["knife", "cup", "hammer"], depth_noise=False)
    meta = _meta(out)
    fx, fy, cx, cy = UMD_INTRINSICS
    h, w = UMD_SIZE
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    for rgb in rgbs:
        m = meta[rgb.relative_to(out).as_posix()]
        assert np.allclose(m["K"], [[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
        e = np.asarray(m["world_to_cam"])
        r, c = e[:3, :3], -e[:3, :3].T @ e[:3, 3]
        d_world = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], -1) @ r  # camera z = 1
        plane_mm = -c[2] / d_world[..., 2] * 1000.0  # z-depth where each ray meets the table z = 0
        depth = cv2.imread(str(rgb).replace("rgb.jpg", "depth.png"), cv2.IMREAD_ANYDEPTH).astype(np.float64)
        gt = loadmat(str(rgb).replace("rgb.jpg", "label.mat"))["gt_label"]
        table = (gt == 0) & (depth > 0)
        assert table.mean() > 0.5
        assert np.max(np.abs(depth[table] - plane_mm[table])) <= 1.0  # mm rounding only
        tool = gt > 0
        # the tool lies on top of the table: never behind it, and mostly well in front of it
        assert np.all(depth[tool] <= plane_mm[tool] + 1.0)
        assert np.median(plane_mm[tool] - depth[tool]) > 3.0
        # back-projected tool points sit on the table, no higher than a tool
        pts = c + d_world[tool] * (depth[tool, None] / 1000.0)
        assert pts[:, 2].min() > -0.002 and pts[:, 2].max() < 0.2
        # the optical axis meets the table at the camera distance (unless the tool is there)
        centre = depth[int(cy) : int(cy) + 2, int(cx) : int(cx) + 2]
        d_mm = m["camera_distance_m"] * 1000.0
        if not tool[int(cy) : int(cy) + 2, int(cx) : int(cx) + 2].any():
            assert np.all(np.abs(centre - d_mm) < 3.0)
        else:
            assert centre.min() < d_mm
        assert 500 <= d_mm <= 900


def test_rays_go_through_integer_pixel_centres():
    cam = umd_camera(look_at((0.2, -0.1, 0.7), (0.01, 0.02, 0.0), roll=0.05))
    rays = cam.rays()
    fx, fy, cx, cy = UMD_INTRINSICS
    assert rays.shape == (480, 640, 6)
    assert np.allclose(rays[..., :3], cam.position, atol=1e-6)
    d_cam = rays[..., 3:] @ cam.world_to_cam[:3, :3].T  # back to the camera frame
    assert np.allclose(d_cam[..., 2], 1.0, atol=1e-5)  # t_hit is z-depth
    assert np.allclose(d_cam[100, 200, :2], [(200 - cx) / fx, (100 - cy) / fy], atol=1e-6)
    assert np.allclose(d_cam, camera_dirs(fx, fy, cx, cy, 640, 480), atol=1e-5)


def test_table_only_view_depth_at_principal_point():
    cam = umd_camera(look_at((0.3, 0.0, 0.6), (0.0, 0.0, 0.0)))
    distance_mm = float(np.hypot(0.3, 0.6)) * 1000.0
    table = Table((2.0, 2.0), (0.0, 0.0), 0.0, (0.6, 0.5, 0.4), 30.0, 0.3, 0.1)
    r = render([], table, cam, Light((0.0, 0.0, 1.0)), np.random.default_rng(0), depth_noise=False)
    assert np.all(r.label == 0)
    assert abs(float(r.depth_mm[239:241, 319:321].mean()) - distance_mm) <= 1.0
    # rows further up the image look further away along the tilted table
    assert r.depth_mm[10, 320] > r.depth_mm[240, 320] > r.depth_mm[470, 320]


def test_depth_noise_is_small_and_seeded(tmp_path):
    clean = render_job(4, FrameJob("bowl", 2, 3), depth_noise=False)[0].depth_mm.astype(np.int32)
    noisy = render_job(4, FrameJob("bowl", 2, 3), depth_noise=True)[0].depth_mm.astype(np.int32)
    assert np.array_equal(clean == 0, noisy == 0)
    diff = (noisy - clean)[clean > 0]
    assert 0.5 < diff.std() < 5.0 and abs(diff.mean()) < 0.5


def test_split_files_parse(small):
    out, rgbs = small
    dirs = sorted(p.parent.name for p in rgbs)
    for name in ("category_split.txt", "novel_split.txt"):
        lines = (out / name).read_text().splitlines()
        parsed = [re.fullmatch(r"([12]) (\S+)", line) for line in lines]
        assert all(parsed), lines
        assert sorted(p.group(2) for p in parsed) == dirs
        assert all((out / "tools" / p.group(2)).is_dir() for p in parsed)
    cat = dict(line.split()[::-1] for line in (out / "category_split.txt").read_text().splitlines())
    assert all(cat[d] == ("1" if d.endswith("_01") else "2") for d in dirs)
    nov = dict(line.split()[::-1] for line in (out / "novel_split.txt").read_text().splitlines())
    # NAMED in canonical order: bowl cup hammer knife mug spoon trowel turner -> last third held out
    assert {d for d, s in nov.items() if s == "2"} == {"spoon_02"}
    cat_entries, nov_entries = splits(["trowel_01", "bowl_02", "turner_02"], ["bowl", "trowel", "turner"])
    assert cat_entries == [("bowl_02", 2), ("trowel_01", 1), ("turner_02", 2)]
    assert nov_entries == [("bowl_02", 1), ("trowel_01", 1), ("turner_02", 2)]


def test_bad_arguments_name_the_problem(tmp_path):
    with pytest.raises(ValueError, match="spork"):
        synth_umd(tmp_path, 1, seed=0, categories=["mug", "spork"])
    with pytest.raises(ValueError, match="seed"):
        synth_umd(tmp_path, 1, seed=-1)
    with pytest.raises(ValueError, match="workers"):
        synth_umd(tmp_path, 1, seed=0, workers=0)
    assert resolve_categories("turner, Mug") == ["mug", "turner"]  # canonical order, case-insensitive
    assert resolve_categories(None) == list(UMD_CATEGORIES)


def test_cli(tmp_path):
    from tools.cli import app

    runner = CliRunner()
    out = tmp_path / "cli"
    res = runner.invoke(app, ["synth", "umd", str(out), "--scenes", "2", "--seed", "9", "--categories", "knife"])
    assert res.exit_code == 0, res.output
    assert str(out / "tools") in res.output and "2 frames" in res.output
    assert sorted(p.name for p in (out / "tools").iterdir()) == ["knife_01", "knife_02"]
    bad = runner.invoke(app, ["synth", "umd", str(tmp_path / "x"), "--categories", "knife,spork"])
    assert bad.exit_code != 0 and "spork" in bad.output


def test_umd_manifest_reader_reads_it(small):
    from manifests.umd import build_umd_manifest

    out, rgbs = small
    table = build_umd_manifest(out, split="category").to_pylist()
    assert sorted(r["rgb_path"] for r in table) == sorted(str(p) for p in rgbs)
    for row in table:
        category = Path(row["rgb_path"]).parent.name.rsplit("_", 1)[0]
        assert row["objects"] == [category]
        assert list(row["intrinsics"]) == list(UMD_INTRINSICS)
        assert Path(row["depth_path"]).is_file() and Path(row["label_path"]).is_file()
        assert row["split"] == ("train" if "_01_" in Path(row["rgb_path"]).name else "test")
    novel_test = build_umd_manifest(out, split="novel", subset="test").to_pylist()
    assert [Path(r["rgb_path"]).parent.name for r in novel_test] == ["spoon_02"]


def test_progress_lines(tmp_path):
    from tools.synth.umd import ProgressPrinter

    lines: list[str] = []
    synth_umd(tmp_path, 3, seed=0, categories=["pot"], progress=ProgressPrinter(every_s=0.0, echo=lines.append))
    assert len(lines) == 3 and lines[-1].startswith("synth umd: 3/3 frames")
    assert "pot_01_00000002_rgb.jpg" in lines[-1]


def test_cli_refuses_a_non_empty_out_unless_overwrite(tmp_path):
    from tools.cli import app

    out = tmp_path / "data"
    (out / "tools").mkdir(parents=True)
    (out / "category_split.txt").write_text("1 mine_01\n")
    runner = CliRunner()
    res = runner.invoke(app, ["synth", "umd", str(out), "--scenes", "1", "--categories", "knife"])
    assert res.exit_code == 2
    assert "not empty" in res.output and "--overwrite" in res.output and "Traceback" not in res.output
    assert (out / "category_split.txt").read_text() == "1 mine_01\n", "nothing written"
    assert not (out / "tools" / "knife_01").exists()
    res = runner.invoke(app, ["synth", "umd", str(out), "--scenes", "1", "--categories", "knife", "--overwrite"])
    assert res.exit_code == 0, res.output
    assert (out / "tools" / "knife_01").is_dir() and "knife_01" in (out / "category_split.txt").read_text()
