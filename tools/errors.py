"""How CLI commands report usage and input errors: one line on stderr, exit code 2."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import typer

from manifests.errors import ManifestError
from storage.errors import ConfigError, RunError, SpecError

USAGE_ERRORS: tuple[type[BaseException], ...] = (ManifestError, ConfigError, SpecError, RunError, FileNotFoundError)


@contextmanager
def usage_errors(*extra: type[BaseException]) -> Iterator[None]:
    try:
        yield
    except (*USAGE_ERRORS, *extra) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
