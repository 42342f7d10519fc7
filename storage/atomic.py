"""The one way files are written: whole on disk or absent (temp file, fsync, rename, fsync of the folder).

Temp files are dot-files ending in `.tmp`, so no glob for `*.parquet`, `*.json` or `*.png` matches a
file still being written, and a killed writer's leftovers are recognisable (`is_temp`). Folders of many
files (exports) are written whole the same way: `atomic_folder` fills a temp folder, then renames it.
"""

from __future__ import annotations

import os
import shutil
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import BinaryIO

TEMP_SUFFIX = ".tmp"


def temp_name(final: Path) -> Path:
    """A unique temp file beside `final` (a dot-file, so globs for the final name's pattern skip it)."""
    return final.with_name(f".{final.name}.{uuid.uuid4().hex[:8]}{TEMP_SUFFIX}")


def is_temp(path: Path) -> bool:
    return path.name.startswith(".") and path.name.endswith(TEMP_SUFFIX)


def fsync_dir(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write(path: str | Path, write: Callable[[BinaryIO], None], parents: bool = True) -> Path:
    """Call `write(fh)` on a temp file beside `path`, fsync it, then rename it to `path` (`parents`: create
    the folder when missing)."""
    path = Path(path)
    if parents:
        path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_name(path)
    try:
        with open(tmp, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)
    return path


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    return atomic_write(path, lambda fh: fh.write(data))


def atomic_write_text(path: str | Path, text: str) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"))


EXPORT_MARKER = ".oval-export"  # names a folder as written by atomic_folder (so it may be replaced)


@contextmanager
def atomic_folder(final: str | Path, marker: str = EXPORT_MARKER) -> Iterator[Path]:
    """Yield a temp folder beside `final` to fill; on success it becomes `final`, on failure it is removed.

    A reader never sees a half-written folder: `final` is either the previous one or the new one whole.
    An existing `final` is replaced only when it is empty or holds `marker` (an earlier output of this
    helper); any other folder or file there is refused before anything is written (FileExistsError), so
    `-o` pointed at a run folder or a dataset cannot delete it.
    """
    final = Path(final)
    if final.exists() or final.is_symlink():
        if not final.is_dir() or final.is_symlink():
            raise FileExistsError(f"{final} exists and is not a folder")
        if any(final.iterdir()) and not (final / marker).is_file():
            raise FileExistsError(
                f"{final} is a non-empty folder that is not an earlier export; choose a new or empty folder"
            )
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = final.with_name(f".{final.name}.{uuid.uuid4().hex[:8]}{TEMP_SUFFIX}")
    tmp.mkdir()
    try:
        yield tmp
        (tmp / marker).write_text("written by oval-prompt; this folder is replaced by the next export into it\n")
        old = None
        if final.exists():
            old = final.with_name(f".{final.name}.{uuid.uuid4().hex[:8]}.old{TEMP_SUFFIX}")
            os.replace(final, old)
        try:
            os.replace(tmp, final)
        except BaseException:
            if old is not None:
                os.replace(old, final)
            raise
        fsync_dir(final.parent)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
