"""Hostile images: a huge image is refused from its header before any decode, the decode cache is
bounded in bytes, and depth must be 16-bit millimetres (PNG) or float metres (TIFF)."""

from __future__ import annotations

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest
from PIL import Image

from manifests.io import read_manifest
from pipeline.config import load_config
from storage import datafiles
from storage.datafiles import check_depth, load_depth, load_label, load_rgb
from storage.errors import ConfigError, InputError
from storage.run_folder import read_records
from tests.helpers.umd_data import ROOT, make_umd, run_oval

ARGS = ["--detector", "gt", "--segmenter", "gt", "--grounding", "table:builtin", "--grasp", "none", "--no-progress"]
HUGE = 20_000  # 20000x20000 = 400 MP: 1.2 GB as RGB, a few hundred KB as a PNG


def huge_png(path, mode="1"):
    Image.new(mode, (HUGE, HUGE)).save(path)  # mode "1" compresses to ~50 KB
    return path


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    folder = tmp_path_factory.mktemp("img")
    root, manifest = make_umd(folder, scenes=3, seed=4)
    return folder, read_manifest(manifest).to_pylist()


def test_a_huge_png_is_refused_from_its_header_without_decoding(tmp_path, monkeypatch):
    path = huge_png(tmp_path / "huge.png")
    assert path.stat().st_size < 1_000_000

    def no_decode(*args, **kwargs):
        raise AssertionError("the image was decoded")

    monkeypatch.setattr(datafiles.cv2, "imread", no_decode)
    for load, what in ((load_rgb, "rgb"), (lambda p: load_label(p), "label")):
        with pytest.raises(InputError, match=rf"{what} file .*huge\.png .*(20000x20000|400000000 pixels)"):
            load(str(path))
    with pytest.raises(InputError, match=r"huge\.png .*(20000x20000|400000000 pixels)"):
        check_depth(str(path), (HUGE, HUGE))


def test_refusing_a_huge_png_keeps_memory_low(tmp_path):
    """In a fresh process (peak RSS is per process): the refusal costs no more than a few MB."""
    path = huge_png(tmp_path / "huge.png")
    code = (
        "import resource, sys\n"
        "from storage.datafiles import load_rgb\n"
        "from storage.errors import InputError\n"
        "before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss\n"
        "try:\n"
        f"    load_rgb({str(path)!r})\n"
        "except InputError as exc:\n"
        "    print('refused', exc)\n"
        "print('grew_kb', resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before)\n"
    )
    res = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert "refused" in res.stdout, res.stdout + res.stderr
    grew_kb = int(res.stdout.split("grew_kb")[1])
    assert grew_kb < 100_000, f"peak RSS grew by {grew_kb} KB"  # a decode as RGB would take 1.2 GB


def test_the_limit_is_a_setting_and_a_config_key(tmp_path):
    img = tmp_path / "a.png"
    cv2.imwrite(str(img), np.zeros((100, 100, 3), np.uint8))
    try:
        datafiles.set_max_image_pixels(9_999)
        with pytest.raises(InputError, match=r"100x100 .*over the limit of 9999 pixels"):
            load_rgb(str(img))
    finally:
        datafiles.set_max_image_pixels(datafiles.DEFAULT_MAX_IMAGE_PIXELS)
    assert load_rgb(str(img)).shape == (100, 100, 3)
    assert load_config(None).run.max_image_pixels == 40_000_000
    for bad in (0, -1, "many", True):
        with pytest.raises(ConfigError, match="max_image_pixels"):
            load_config(None, {"run": {"max_image_pixels": bad}})


def test_the_decode_cache_is_bounded_in_bytes(tmp_path, monkeypatch):
    datafiles.clear_cache()
    monkeypatch.setattr(datafiles, "CACHE_BYTES", 3 * 100 * 100 * 3)  # room for three 100x100 RGB images
    for k in range(6):
        p = tmp_path / f"{k}.png"
        cv2.imwrite(str(p), np.full((100, 100, 3), k, np.uint8))
        assert load_rgb(str(p))[0, 0, 0] == k
        entries, nbytes = datafiles.cache_stats()
        assert nbytes <= datafiles.CACHE_BYTES and entries <= 3
    big = tmp_path / "big.png"
    cv2.imwrite(str(big), np.zeros((200, 200, 3), np.uint8))  # larger than the whole cache: not kept
    load_rgb(str(big))
    assert datafiles.cache_stats()[1] <= datafiles.CACHE_BYTES
    datafiles.clear_cache()


def test_an_8_bit_depth_png_is_bad_input(tmp_path):
    p = tmp_path / "d8.png"
    cv2.imwrite(str(p), np.full((4, 6), 200, np.uint8))
    with pytest.raises(InputError, match=r"d8\.png is a 'L' image: depth must be a 16-bit"):
        check_depth(str(p), (4, 6))
    with pytest.raises(InputError, match=r"d8\.png .*16-bit single-channel PNG in millimetres"):
        load_depth(str(p))


def test_depth_16_bit_png_in_mm_and_float_tiff_in_metres(tmp_path):
    png = tmp_path / "d.png"
    cv2.imwrite(str(png), np.full((4, 6), 1234, np.uint16))
    check_depth(str(png), (4, 6))
    assert np.allclose(load_depth(str(png)), 1.234)
    tif = tmp_path / "d.tiff"
    metres = np.full((4, 6), 0.75, np.float32)
    metres[0, 0] = np.nan
    cv2.imwrite(str(tif), metres)
    check_depth(str(tif), (4, 6))
    got = load_depth(str(tif), (4, 6))
    assert got.dtype == np.float32 and got[0, 0] == 0 and np.allclose(got[1:], 0.75)
    # 16-bit integers in a TIFF are not guessed at (millimetres or not?)
    cv2.imwrite(str(tmp_path / "i.tiff"), np.full((4, 6), 1234, np.uint16))
    with pytest.raises(InputError, match="depth must be"):
        check_depth(str(tmp_path / "i.tiff"), (4, 6))


def test_in_a_run_huge_images_and_8_bit_depth_are_bad_input_and_the_rest_ok(corpus, tmp_path):
    folder, rows = corpus
    good, base = rows[1:], rows[0]
    huge_rgb = dict(base, item_id="bad/huge_rgb", rgb_path=str(huge_png(tmp_path / "huge_rgb.png")))
    huge_depth = dict(base, item_id="bad/huge_depth", depth_path=str(huge_png(tmp_path / "huge_depth.png")))
    d8 = tmp_path / "depth8.png"
    cv2.imwrite(str(d8), np.full((480, 640), 90, np.uint8))
    depth8 = dict(base, item_id="bad/depth8", depth_path=str(d8))
    manifest = tmp_path / "m.jsonl"
    manifest.write_text("".join(json.dumps(r) + "\n" for r in [*good, huge_rgb, huge_depth, depth8]))
    out = tmp_path / "out"
    res = run_oval(["label", str(manifest), "-o", str(out), *ARGS])
    assert res.returncode == 1, res.stderr[-2000:]
    records = {r["item_id"]: r for r in read_records(out).to_pylist()}
    assert all(records[r["item_id"]]["status"] == "ok" for r in good)
    expect = {"bad/huge_rgb": "huge_rgb.png", "bad/huge_depth": "huge_depth.png", "bad/depth8": "depth8.png"}
    for item_id, name in expect.items():
        rec = records[item_id]
        assert rec["status"] == "bad_input", (item_id, rec["error"])
        assert name in rec["error"], rec["error"]
    assert "20000x20000" in records["bad/huge_rgb"]["error"] or "400000000" in records["bad/huge_rgb"]["error"]
    assert "16-bit" in records["bad/depth8"]["error"]


def test_the_configured_limit_reaches_the_workers(corpus, tmp_path):
    folder, rows = corpus
    manifest = tmp_path / "m.jsonl"
    manifest.write_text("".join(json.dumps(r) + "\n" for r in rows[:1]))
    config = tmp_path / "run.toml"
    config.write_text("[run]\nmax_image_pixels = 300000\n")  # below the synth frames' 640x480 = 307200
    out = tmp_path / "out"
    res = run_oval(["label", str(manifest), "-o", str(out), "--config", str(config), *ARGS])
    assert res.returncode == 1, res.stderr[-2000:]
    [rec] = [r for r in read_records(out).to_pylist()][:1]
    assert rec["status"] == "bad_input" and "640x480" in rec["error"] and "300000" in rec["error"]


def test_a_label_mat_over_the_limit_is_refused_from_its_header(tmp_path, monkeypatch):
    from scipy.io import savemat

    path = tmp_path / "label.mat"
    savemat(path, {"gt_label": np.zeros((300, 400), np.uint8)}, do_compression=True)
    import scipy.io

    def no_load(*args, **kwargs):
        raise AssertionError("the label was decoded")

    monkeypatch.setattr(scipy.io, "loadmat", no_load)
    try:
        datafiles.set_max_image_pixels(100_000)
        with pytest.raises(InputError, match=r"label\.mat: gt_label is \(300, 400\), over the limit of 100000"):
            load_label(str(path))
    finally:
        datafiles.set_max_image_pixels(datafiles.DEFAULT_MAX_IMAGE_PIXELS)


def test_every_stage_worker_gets_the_runs_limit_when_it_builds_its_stage(tmp_path):
    from pipeline.build import build_stage

    config = load_config(None, {"grasp": {"backend": "antipodal"}, "run": {"max_image_pixels": 123_456}})
    try:
        for name in ("segment", "grasp"):
            datafiles.set_max_image_pixels(datafiles.DEFAULT_MAX_IMAGE_PIXELS)
            build_stage(name, config, tmp_path)  # what a segment or grasp actor runs in its own process
            assert datafiles.max_image_pixels() == 123_456
    finally:
        datafiles.set_max_image_pixels(datafiles.DEFAULT_MAX_IMAGE_PIXELS)
