"""File names of exported records: made from item ids, bounded in length, checked before anything is written.

Every folder export plans all its relative paths first (`check_plan`): two records on one path, a record
on a name the export writes itself (`index.jsonl`, `objects.json`, ...), or a file where another record
needs a folder are errors naming both, raised before the first byte is written. Then the export fills a
temp folder (`storage.atomic.atomic_folder`), so a failure leaves no partial output.
"""

from __future__ import annotations

import hashlib
import re
from collections.abc import Iterable
from pathlib import PurePosixPath

from storage.errors import RunError

MAX_COMPONENT = 120  # characters (ASCII after `safe_component`), well under every file system's 255 bytes
HASH_CHARS = 12
_UNSAFE = re.compile(r"[^A-Za-z0-9._-]")


def bounded(name: str, limit: int = MAX_COMPONENT, keep_suffix: str = "") -> str:
    """`name` if it fits in `limit` characters, else its head + `-` + 12 hex of its SHA-1 (+ `keep_suffix`).

    The hash is of the whole original name, so two long names that share a head stay distinct.
    """
    if len(name.encode("utf-8")) <= limit:
        return name
    digest = hashlib.sha1(name.encode("utf-8")).hexdigest()[:HASH_CHARS]
    stem = name[: len(name) - len(keep_suffix)] if keep_suffix and name.endswith(keep_suffix) else name
    room = limit - HASH_CHARS - 1 - len(keep_suffix.encode("utf-8"))
    head = stem.encode("utf-8")[:room].decode("utf-8", errors="ignore")
    return f"{head}-{digest}{keep_suffix}"


def safe_component(text: str) -> str:
    """One path component: characters outside [A-Za-z0-9._-] become `_`; empty, `.` and `..` become `_`."""
    part = _UNSAFE.sub("_", text)
    return part if part not in ("", ".", "..") else "_"


def record_path(item_id: str, task: str, ext: str) -> str:
    """`<item id folders>/<last>__<task><ext>`, every component safe and bounded (see docs/exports.md)."""
    parts = [bounded(safe_component(p)) for p in item_id.split("/")]
    name = parts[-1] + "__" + safe_component(task) + ext
    parts[-1] = bounded(name, keep_suffix=ext)
    return "/".join(parts)


def raw_id_parts(item_id: str) -> list[str] | None:
    """The item id's components kept as they are (the layout `oval score --predictions` reads), each bounded.

    None for an id that would leave its folder: empty, absolute, with a `.`/`..`/empty component, a
    backslash or a NUL byte.
    """
    if not item_id or item_id.startswith("/") or "\\" in item_id or "\x00" in item_id:
        return None
    parts = item_id.split("/")
    if any(p in ("", ".", "..") for p in parts):
        return None
    return [bounded(p) for p in parts]


def check_plan(paths: Iterable[tuple[str, str]], reserved: Iterable[str] = ()) -> None:
    """Refuse a plan of (relative path, who) pairs in which two writers meet; raises RunError naming both.

    Meeting: the same path twice, a path equal to a `reserved` name, or a path that another path needs
    as a folder (`a/b.png` and `a/b.png/c.png`).
    """
    owner: dict[str, str] = {name: f"the export's own {name}" for name in reserved}
    folders: dict[str, str] = {}
    for path, who in paths:
        if path in owner:
            raise RunError(f"{who} and {owner[path]} map to the same file {path!r}")
        if path in folders:
            raise RunError(f"{who} writes the file {path!r}, which {folders[path]} needs as a folder")
        owner[path] = who
        for parent in PurePosixPath(path).parents:
            p = str(parent)
            if p == ".":
                continue
            if p in owner:
                raise RunError(f"{who} needs {p!r} as a folder, but {owner[p]} writes a file there")
            folders.setdefault(p, who)


# ---- the predictions folder that `oval score --predictions` reads and `oval export masks` writes ----


def image_id(item_id: str, task: str) -> str:
    """The item id without a trailing `:<task>` (AGD20K per-task rows carry it)."""
    suffix = ":" + task
    return item_id[: -len(suffix)] if item_id.endswith(suffix) else item_id


def prediction_relpath(item_id: str, task: str) -> str | None:
    """`<image_id>/<task>.png` inside a predictions folder, or None for an id or task that would leave it."""
    parts = raw_id_parts(image_id(item_id, task))
    task_parts = raw_id_parts(task)
    if parts is None or task_parts is None or len(task_parts) != 1:
        return None
    return "/".join([*parts, bounded(f"{task}.png", keep_suffix=".png")])
