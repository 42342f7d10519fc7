"""Progress bars of the command line: tqdm on stderr (stdout stays the command's output), off with --no-progress;
and the run-folder argument the commands that read a finished run share.

Imports nothing from the project, so every tool may use it.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Annotated, Any

import typer
from tqdm import tqdm

ProgressOpt = Annotated[bool, typer.Option("--progress/--no-progress", help="Show a progress bar (on stderr).")]
RunDirArg = Annotated[str, typer.Argument(help="The run directory (the -o of `oval label`): a path or an s3:// URI.",
                                          show_default=False)]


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
