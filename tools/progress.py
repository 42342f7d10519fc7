"""Progress bars of the command line: tqdm on stderr (stdout stays the command's output), off with --no-progress.

Imports nothing from the project, so every tool may use it.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Annotated, Any

import typer
from tqdm import tqdm

ProgressOpt = Annotated[bool, typer.Option("--progress/--no-progress", help="Show a progress bar (on stderr).")]


def progress_bar(
    iterable: Iterable[Any] | None = None,
    *,
    desc: str,
    unit: str = "it",
    total: int | None = None,
    enabled: bool = True,
) -> tqdm:
    """A tqdm bar on stderr (tqdm's own defaults otherwise); `enabled=False` draws nothing."""
    return tqdm(iterable, desc=desc, unit=unit, total=total, disable=not enabled)
