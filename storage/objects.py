"""A run folder in object storage: `ObjectPath`, a location behind a URI (`s3://bucket/out/records/...`)
with the small part of pathlib.Path's interface the run folder uses, over pyarrow.fs (storage/fs.py).

The run folder's code (storage/run_folder.py) is written against that interface, so the same functions
read and write a local OUT (Path: temp file + fsync + rename) and one in object storage (ObjectPath). What
differs is kept here:

- An object is whole or absent: it is serialised in memory first, then sent in one upload, so a writer
  killed or failing half-way leaves no object (no temp name, no rename, nothing to fsync).
- There are no folders: a prefix exists while an object is under it, `mkdir` does nothing, and a folder is
  removed by deleting every object under its prefix (`remove_tree`).
- A rename is a server-side copy and a delete (`replace`): not atomic, but the run folder only moves
  objects the run's lock holder owns (a staged shard into records/, a bad shard into quarantine/), and a
  key is in one place or the other, or (killed between the two) in both, which the next run resolves.
- Every whole read is bounded (`read_bytes(limit)`): a lock object or run.json is small, and one that is
  not is refused, never read into memory. A Parquet object (a record shard, a todo part) is read in
  ranges, and one over storage/run_folder.py's MAX_SHARD_BYTES is refused before any of it is read.

An ObjectPath pickles as its URI; its filesystem is built from the environment (the AWS variables) in
the process that uses it, so no credential travels with it or is written anywhere.
"""

from __future__ import annotations

import fnmatch
from collections.abc import Callable, Iterator
from typing import BinaryIO

import pyarrow as pa
import pyarrow.fs as pafs

from storage.errors import RunError
from storage.fs import filesystem, is_uri


class ObjectPath:
    """A location in a pyarrow filesystem named by its URI; its str is the URI."""

    __slots__ = ("uri",)

    def __init__(self, uri: str | ObjectPath):
        text = str(uri)
        if not is_uri(text):
            raise ValueError(f"{text!r} is not a URI")
        scheme, rest = text.split("://", 1)
        self.uri = f"{scheme}://{rest.rstrip('/')}"

    # ---- naming (no I/O) ----

    def __str__(self) -> str:
        return self.uri

    def __repr__(self) -> str:
        return f"ObjectPath({self.uri!r})"

    def __eq__(self, other: object) -> bool:
        return isinstance(other, ObjectPath) and other.uri == self.uri

    def __hash__(self) -> int:
        return hash(self.uri)

    def __lt__(self, other: ObjectPath) -> bool:
        return self.uri < other.uri

    def __truediv__(self, name: str) -> ObjectPath:
        return ObjectPath(f"{self.uri}/{name}")

    def __reduce__(self):
        return (ObjectPath, (self.uri,))

    @property
    def name(self) -> str:
        return self.uri.split("://", 1)[1].rsplit("/", 1)[-1]

    @property
    def parent(self) -> ObjectPath:
        scheme, rest = self.uri.split("://", 1)
        return ObjectPath(f"{scheme}://{rest.rsplit('/', 1)[0]}") if "/" in rest else self

    @property
    def suffix(self) -> str:
        name = self.name
        return name[name.rfind("."):] if "." in name.lstrip(".") else ""

    @property
    def stem(self) -> str:
        return self.name[: len(self.name) - len(self.suffix)] if self.suffix else self.name

    def with_name(self, name: str) -> ObjectPath:
        return self.parent / name

    # ---- I/O ----

    def _fs(self) -> tuple[pafs.FileSystem, str]:
        return filesystem(self.uri)

    def _info(self) -> pafs.FileInfo:
        fs, inner = self._fs()
        try:
            return fs.get_file_info(inner)
        except OSError as exc:
            raise RunError(f"cannot reach {self.uri}: {exc}") from exc

    def exists(self) -> bool:
        return self._info().type != pafs.FileType.NotFound

    def is_dir(self) -> bool:
        return self._info().type == pafs.FileType.Directory

    def is_file(self) -> bool:
        return self._info().type == pafs.FileType.File

    def size(self) -> int | None:
        info = self._info()
        return info.size if info.type == pafs.FileType.File else None

    def _listing(self) -> list[pafs.FileInfo]:
        """What lies right under this prefix, sorted by name (empty when nothing does)."""
        fs, inner = self._fs()
        try:
            infos = fs.get_file_info(pafs.FileSelector(inner, allow_not_found=True, recursive=False))
        except OSError as exc:
            raise RunError(f"cannot list {self.uri}: {exc}") from exc
        return sorted(infos, key=lambda i: i.path)

    def iterdir(self) -> Iterator[ObjectPath]:
        """The objects and prefixes right under this one (empty when there are none)."""
        for info in self._listing():
            yield self / info.base_name

    def glob(self, pattern: str) -> Iterator[ObjectPath]:
        """The objects right under this prefix whose names match `pattern` (no recursion, no prefixes)."""
        for info in self._listing():
            if info.type == pafs.FileType.File and fnmatch.fnmatchcase(info.base_name, pattern):
                yield self / info.base_name

    def mkdir(self, parents: bool = False, exist_ok: bool = False) -> None:
        """Nothing: a prefix needs no folder object."""

    def unlink(self, missing_ok: bool = False) -> None:
        fs, inner = self._fs()
        try:
            fs.delete_file(inner)
        except FileNotFoundError:
            if not missing_ok:
                raise
        except OSError as exc:
            if not (missing_ok and not self.exists()):
                raise RunError(f"cannot delete {self.uri}: {exc}") from exc

    def replace(self, target: ObjectPath) -> ObjectPath:
        """Move this object to `target` (a server-side copy, then a delete of this one)."""
        fs, src = self._fs()
        _, dst = target._fs()
        try:
            fs.copy_file(src, dst)
        except FileNotFoundError:
            raise
        except OSError as exc:
            if not self.exists():  # S3 answers a copy of a missing key with a plain 404
                raise FileNotFoundError(f"{self.uri} not found") from None
            raise RunError(f"cannot copy {self.uri} to {target.uri}: {exc}") from exc
        self.unlink(missing_ok=True)
        return target

    def remove_tree(self) -> None:
        """Delete every object under this prefix (and the prefix itself); nothing when there is none."""
        fs, inner = self._fs()
        if fs.get_file_info(inner).type == pafs.FileType.NotFound:
            return
        try:
            fs.delete_dir(inner)
        except FileNotFoundError:
            pass
        except OSError as exc:
            raise RunError(f"cannot delete {self.uri}/: {exc}") from exc

    def open_input(self) -> pa.NativeFile:
        fs, inner = self._fs()
        return fs.open_input_file(inner)

    def read_bytes(self, limit: int) -> bytes:
        """The whole object; a RunError naming it when it is over `limit` bytes (checked before reading,
        and again while reading, so an object that grows in between is refused too)."""
        size = self.size()
        if size is not None and size > limit:
            raise RunError(f"{self.uri} is {size} bytes, over the limit of {limit} bytes: refused")
        with self.open_input() as fh:
            data = fh.read(limit + 1)
        if len(data) > limit:
            raise RunError(f"{self.uri} is over the limit of {limit} bytes: refused")
        return bytes(data)

    def write_bytes(self, data: bytes) -> None:
        """One object, whole or absent: the bytes are sent in one upload."""
        fs, inner = self._fs()
        try:
            with fs.open_output_stream(inner) as fh:
                fh.write(data)
        except OSError as exc:
            raise RunError(f"cannot write {self.uri}: {exc}") from exc


def write_whole(path: ObjectPath, write: Callable[[BinaryIO], None]) -> ObjectPath:
    """Call `write(fh)` on an in-memory buffer, then upload the result as one object: a `write` that
    fails uploads nothing."""
    sink = pa.BufferOutputStream()
    write(sink)
    path.write_bytes(sink.getvalue().to_pybytes())
    return path
