"""UMD part-affordance dataset: one row per frame that has a label.mat, from a split file."""

from __future__ import annotations

import re
from pathlib import Path

import pyarrow as pa

from manifests.errors import ManifestError
from manifests.ids import item_id
from schemas.manifest import MANIFEST_SCHEMA
from schemas.vocab import UMD_CATEGORIES, UMD_INTRINSICS, umd_tasks

SPLITS = ("category", "novel")
SUBSETS = {"train": "1", "test": "2"}
_TOOL_DIR = re.compile(r"^([a-z_]+?)_(\d+)$")


def read_split(path: Path) -> list[tuple[str, str]]:
    """[(flag '1'|'2', tool_dir)], checking every line."""
    if not path.is_file():
        raise ManifestError(f"split file not found: {path}")
    out = []
    for n, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        parts = line.split()
        if len(parts) != 2 or parts[0] not in ("1", "2"):
            raise ManifestError(f"{path}:{n}: malformed split line {line!r} (expected '<1|2> <tool_dir>')")
        out.append((parts[0], parts[1]))
    return out


def category_of(tool_dir: str, where: str) -> str:
    m = _TOOL_DIR.match(tool_dir)
    if not m or m.group(1) not in UMD_CATEGORIES:
        raise ManifestError(f"{where}: {tool_dir!r} is not a UMD tool directory (<category>_<NN>)")
    return m.group(1)


def build_umd_manifest(root: str | Path, split: str = "category", subset: str = "all") -> pa.Table:
    root = Path(root).resolve()
    if not root.is_dir():
        raise ManifestError(f"UMD root not found: {root}")
    if split not in SPLITS:
        raise ManifestError(f"unknown UMD split {split!r}; use one of {SPLITS}")
    if subset not in (*SUBSETS, "all"):
        raise ManifestError(f"unknown UMD subset {subset!r}; use train, test or all")
    split_file = root / f"{split}_split.txt"
    entries = read_split(split_file)
    tools = root / "tools" if (root / "tools").is_dir() else root
    rows = []
    for n, (flag, tool_dir) in enumerate(entries, start=1):
        if subset != "all" and SUBSETS[subset] != flag:
            continue
        category = category_of(tool_dir, f"{split_file}:{n}")
        folder = tools / tool_dir
        if not folder.is_dir():
            raise ManifestError(f"{split_file}:{n}: tool directory not found: {folder}")
        for label in sorted(folder.glob(f"{tool_dir}_*_label.mat")):
            stem = label.name[: -len("_label.mat")]
            rgb = folder / f"{stem}_rgb.jpg"
            depth = folder / f"{stem}_depth.png"
            rows.append(
                {
                    "item_id": item_id(root, rgb, strip_suffix="_rgb"),
                    "source": "umd",
                    "rel_path": rgb.relative_to(root).as_posix(),
                    "rgb_path": str(rgb),
                    "depth_path": str(depth),
                    "label_path": str(label),
                    "intrinsics": list(UMD_INTRINSICS),
                    "objects": [category],
                    "tasks": umd_tasks(category),
                    "split": "train" if flag == "1" else "test",
                }
            )
    return pa.Table.from_pylist(rows, schema=MANIFEST_SCHEMA)
