"""Reading a review file with its size bounded (exports can be large; a hostile one must not exhaust memory)."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from storage.errors import InputError

MAX_BYTES = int(os.environ.get("OVAL_REVIEW_MAX_BYTES", 1 << 30))  # 1 GiB


def read_text(path: Path, max_bytes: int | None = None) -> str:
    limit = MAX_BYTES if max_bytes is None else max_bytes
    if not path.is_file():
        raise InputError(f"{path}: file not found")
    size = path.stat().st_size
    if size > limit:
        raise InputError(f"{path}: {size} bytes, more than the limit of {limit} (OVAL_REVIEW_MAX_BYTES)")
    try:
        return path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot be read as UTF-8 text: {exc}") from exc


def read_json(path: Path, max_bytes: int | None = None) -> Any:
    try:
        return json.loads(read_text(path, max_bytes))
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}: not valid JSON: line {exc.lineno} column {exc.colno}: {exc.msg}") from exc
