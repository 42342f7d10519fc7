"""`synth_umd`: a synthetic data set in the UMD part-affordance layout.

Frames are dealt round-robin over (category, instance) so that a few frames already cover many
categories and both instances. A frame's pixels depend only on (seed, tool dir, frame index): the tool
instance's shape and colours come from a generator seeded with (seed, tool dir, 0), the frame's pose,
camera, table, light and noise from (seed, tool dir, frame). A larger `scenes` therefore writes a superset
of a smaller one, byte for byte.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing
import time
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from schemas.vocab import UMD_CATEGORIES
from storage.errors import RunError
from tools.synth.render import Rendered, render
from tools.synth.scene import FrameScene, sample_scene
from tools.synth.shapes import Part, build_tool
from tools.synth.writer import frame_paths, write_frame, write_split

INSTANCES = 2  # tool dirs <category>_01, <category>_02
META_FILE = "synth_meta.jsonl"


@dataclass(frozen=True)
class FrameJob:
    category: str
    instance: int
    frame: int  # 1-based, as in UMD file names

    @property
    def tool_dir(self) -> str:
        return f"{self.category}_{self.instance:02d}"


def resolve_categories(categories: Iterable[str] | None) -> list[str]:
    """Selected categories in UMD's canonical order; unknown names are an error that lists the known ones."""
    if categories is None:
        return list(UMD_CATEGORIES)
    if isinstance(categories, str):  # "mug,knife" rather than ["mug", "knife"]
        categories = categories.split(",")
    wanted = [c.strip().lower() for c in categories if c.strip()]
    unknown = [c for c in wanted if c not in UMD_CATEGORIES]
    if unknown:
        raise ValueError(f"unknown UMD categories {unknown}; known: {', '.join(UMD_CATEGORIES)}")
    if not wanted:
        raise ValueError("no categories selected")
    return [c for c in UMD_CATEGORIES if c in set(wanted)]


def check_out_dir(out: Path, overwrite: bool) -> None:
    """A data set is never written over another by accident: OUT must be new or empty unless `overwrite`."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise RunError(f"output {out} exists and is not a directory")
    if not overwrite and out.is_dir() and any(out.iterdir()):
        raise RunError(f"output {out} is not empty: pass --overwrite to write into it (same-named files are "
                       "replaced and the split files rewritten)")


def plan(scenes: int, categories: list[str]) -> list[FrameJob]:
    """`scenes` frames dealt round-robin: first every category once (instances alternating), then the
    complementary instances, then frame 2 of everything, and so on."""
    if scenes < 0:
        raise ValueError(f"scenes must be >= 0, got {scenes}")
    slots = [(c, (i + r) % INSTANCES + 1) for r in range(INSTANCES) for i, c in enumerate(categories)]
    return [FrameJob(*slots[k % len(slots)], frame=k // len(slots) + 1) for k in range(scenes)]


def _rng(seed: int, tool_dir: str, index: int) -> np.random.Generator:
    key = int.from_bytes(hashlib.sha256(tool_dir.encode()).digest()[:8], "little")
    return np.random.default_rng(np.random.SeedSequence([seed, key, index]))


@lru_cache(maxsize=64)
def build_instance(seed: int, category: str, instance: int) -> tuple[Part, ...]:
    """The tool of dir `<category>_<instance:02d>` under `seed` (the same in every frame, cached)."""
    return tuple(build_tool(category, _rng(seed, f"{category}_{instance:02d}", 0)))


def render_job(seed: int, job: FrameJob, depth_noise: bool = True,
               nthreads: int = 0) -> tuple[Rendered, FrameScene]:
    """Render one frame (arrays in memory, nothing written)."""
    tool = list(build_instance(seed, job.category, job.instance))
    rng = _rng(seed, job.tool_dir, job.frame)
    scene = sample_scene(tool, rng)
    return render(scene.parts, scene.table, scene.camera, scene.light, rng, depth_noise=depth_noise,
                  nthreads=nthreads), scene


def write_job(out: Path, seed: int, job: FrameJob, depth_noise: bool = True, nthreads: int = 0) -> str:
    """Render and write one frame; return its synth_meta.jsonl line."""
    frame, scene = render_job(seed, job, depth_noise=depth_noise, nthreads=nthreads)
    paths = frame_paths(out / "tools", job.tool_dir, job.frame)
    write_frame(paths, frame.rgb, frame.depth_mm, frame.label)
    meta = {"rgb": paths["rgb"].relative_to(out).as_posix(), "tool_dir": job.tool_dir,
            "category": job.category, "frame": job.frame, "seed": seed, **scene.meta()}
    return json.dumps(meta, sort_keys=True) + "\n"


def splits(tool_dirs: Iterable[str], categories: list[str]) -> tuple[list[tuple[str, int]], list[tuple[str, int]]]:
    """(category_split, novel_split) entries.

    category split: instance 01 of every tool trains (1), other instances test (2).
    novel split: the last third of the selected categories (canonical order, at least one when two or more
    are selected) are held out as test (2); the rest train (1).
    """
    n_novel = 0 if len(categories) < 2 else max(1, round(len(categories) / 3))
    novel = set(categories[len(categories) - n_novel:])
    dirs = sorted(set(tool_dirs))
    cat = [(d, 1 if d.rsplit("_", 1)[1] == "01" else 2) for d in dirs]
    nov = [(d, 2 if d.rsplit("_", 1)[0] in novel else 1) for d in dirs]
    return cat, nov


def synth_umd(out: Path, scenes: int, seed: int, categories: list[str] | None = None, *,
              depth_noise: bool = True, workers: int = 1,
              progress: Callable[[int, int, Path], None] | None = None) -> list[Path]:
    """Write `scenes` frames under `out` in the UMD layout; return their rgb paths in plan order.

    Also writes `out/category_split.txt`, `out/novel_split.txt` (the tool dirs written by this call) and
    `out/synth_meta.jsonl` (per frame: camera K and world_to_cam, camera distance, tool pose, table z = 0).
    `workers` > 1 renders in that many processes (one ray-casting thread each); the files are the same.
    """
    if seed < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    out = Path(out)
    cats = resolve_categories(categories)
    jobs = plan(scenes, cats)
    out.mkdir(parents=True, exist_ok=True)
    written = [frame_paths(out / "tools", j.tool_dir, j.frame)["rgb"] for j in jobs]
    meta_lines: list[str] = []
    if workers == 1 or len(jobs) < 2:
        for k, job in enumerate(jobs):
            meta_lines.append(write_job(out, seed, job, depth_noise))
            if progress is not None:
                progress(k + 1, len(jobs), written[k])
    else:
        ctx = multiprocessing.get_context("spawn")  # a clean process: no forked open3d/TBB thread state
        with ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=ctx) as pool:
            results = pool.map(write_job, [out] * len(jobs), [seed] * len(jobs), jobs,
                               [depth_noise] * len(jobs), [1] * len(jobs), chunksize=4)
            for k, line in enumerate(results):
                meta_lines.append(line)
                if progress is not None:
                    progress(k + 1, len(jobs), written[k])
    cat, nov = splits((j.tool_dir for j in jobs), cats)
    write_split(out / "category_split.txt", cat)
    write_split(out / "novel_split.txt", nov)
    (out / META_FILE).write_text("".join(meta_lines))
    return written


class ProgressPrinter:
    """A progress line on stderr about every `every_s` seconds, and at the end."""

    def __init__(self, every_s: float = 2.0, echo: Callable[[str], None] | None = None):
        import sys

        self.every_s = every_s
        self.echo = echo or (lambda s: print(s, file=sys.stderr, flush=True))
        self.t0 = time.perf_counter()
        self.last = self.t0

    def __call__(self, done: int, total: int, path: Path) -> None:
        now = time.perf_counter()
        if done == total or now - self.last >= self.every_s:
            self.last = now
            rate = (now - self.t0) / done
            self.echo(f"synth umd: {done}/{total} frames ({rate:.3f} s/frame), last {path.name}")
