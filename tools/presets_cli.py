"""`oval presets [NAME]`: list the shipped run presets with the checkpoints they use, or print one."""

from __future__ import annotations

from typing import Annotated

import typer

from pipeline.presets import list_presets, preset_text
from tools.errors import usage_errors


def presets_command(
    name: Annotated[str | None, typer.Argument(help="Print this preset's TOML (a run.toml you can copy).")] = None,
) -> None:
    """List the presets `oval label --preset NAME` accepts, with the checkpoints each downloads on first use.

    Examples:

        oval presets

        oval presets oval-prompt > run.toml
    """
    with usage_errors():
        if name:
            typer.echo(preset_text(name), nl=False)
            return
        for preset, description, checkpoints in list_presets():
            typer.echo(f"{preset}: {description}")
            for ckpt in checkpoints:
                typer.echo(f"    - {ckpt}")
