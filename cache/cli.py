"""`oval cache ...`: look into, move and replay the prompt store."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from cache.store import PromptStore, StoreError, StoreReader
from cache.table import TableExportError, table_toml

cache_app = typer.Typer(
    name="cache",
    help="""The prompt store: stats, export/import JSONL, clear, and export as a grounding table.

    Examples:

        oval cache stats -s runs/umd

        oval cache table -s runs/umd -o grounding.toml
    """,
    no_args_is_help=True,
)

StoreOpt = Annotated[Path, typer.Option(
    "--store", "-s", envvar="OVAL_PROMPT_STORE",
    help="The prompt-store directory (a run's OUT/prompt-store; passing OUT works too).",
)]


def _fail(exc: Exception) -> typer.Exit:
    typer.echo(f"error: {exc}", err=True)
    return typer.Exit(2)


def _reader(path: Path) -> StoreReader:
    """The store, read-only (stats, export and table never write to it)."""
    try:
        return StoreReader(_store_dir(path))
    except StoreError as exc:
        raise _fail(exc) from None


def _store_dir(path: Path, must_exist: bool = True) -> Path:
    if (path / "prompt-store").is_dir():
        path = path / "prompt-store"
    if must_exist and not path.is_dir():
        typer.echo(f"error: no prompt store at {path}", err=True)
        raise typer.Exit(2)
    return path


@cache_app.command("stats")
def stats(store: StoreOpt, as_json: Annotated[bool, typer.Option("--json", help="Print JSON.")] = False) -> None:
    """How many answers the store holds, by prompt kind and model, and their tokens.

    Examples:

        oval cache stats -s runs/umd

        oval cache stats -s runs/umd/prompt-store --json
    """
    try:
        st = _reader(store).stats()
    except StoreError as exc:
        raise _fail(exc) from None
    if as_json:
        typer.echo(json.dumps(st, indent=2, sort_keys=True))
        return
    kinds = ", ".join(f"{k} {v}" for k, v in st["by_kind"].items())
    models = ", ".join(f"{m} {n}" for m, n in sorted(st["models"].items())) or "-"
    typer.echo(f"entries: {st['entries']} ({kinds})")
    typer.echo(f"models: {models}")
    typer.echo(f"tokens: prompt {st['prompt_tokens']}, completion {st['completion_tokens']}")
    typer.echo(f"answers that needed a follow-up: {st['followups']}")
    typer.echo(f"size: {st['bytes']} bytes")


@cache_app.command("export")
def export(file: Annotated[Path, typer.Argument(help="JSONL file to write.")], store: StoreOpt) -> None:
    """Write every entry as one JSON line (sorted by key).

    Examples:

        oval cache export answers.jsonl -s runs/umd
    """
    try:
        n = _reader(store).export_jsonl(file)
    except StoreError as exc:
        raise _fail(exc) from None
    typer.echo(f"exported {n} entries to {file}")


@cache_app.command("import")
def import_(
    file: Annotated[Path, typer.Argument(exists=True, dir_okay=False, help="JSONL from `oval cache export`.")],
    store: StoreOpt,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace entries the store has.")] = False,
    skip_bad: Annotated[bool, typer.Option(
        "--skip-bad", help="Import the good lines and report the bad ones (default: a bad line imports nothing).",
    )] = False,
) -> None:
    """Add entries from a JSONL export.

    Every field of every line is checked (types, sizes, the key is its
    request's digest); a bad line is reported with its line number and
    nothing is imported, unless --skip-bad.

    Examples:

        oval cache import answers.jsonl -s runs/new

        oval cache import answers.jsonl -s runs/new --skip-bad --overwrite
    """
    bad: list[str] = []

    def report(message: str) -> None:
        bad.append(message)
        typer.echo(f"skipped {message}", err=True)

    try:
        added, skipped = PromptStore(_store_dir(store, must_exist=False)).import_jsonl(
            file, overwrite, on_bad=report if skip_bad else None
        )
    except StoreError as exc:
        raise _fail(exc) from None
    typer.echo(f"imported {added} entries, skipped {skipped} already present"
               + (f" and {len(bad)} bad lines" if bad else ""))


@cache_app.command("clear")
def clear(store: StoreOpt, yes: Annotated[bool, typer.Option("--yes", "-y", help="Do not ask.")] = False) -> None:
    """Delete every entry.

    Examples:

        oval cache clear -s runs/umd --yes
    """
    path = _store_dir(store)
    if not yes and not typer.confirm(f"delete every entry in {path}?"):
        raise typer.Exit(1)
    try:
        n = PromptStore(path).clear()
    except StoreError as exc:
        raise _fail(exc) from None
    typer.echo(f"cleared {n} entries")


@cache_app.command("table")
def table(
    output: Annotated[Path, typer.Option("--output", "-o", help="grounding.toml to write.")],
    store: StoreOpt,
    model: Annotated[str | None, typer.Option("--model", help="Which model (when the store holds several).")] = None,
) -> None:
    """Write the store's decisions as a grounding table; replay it with `--grounding table:FILE`.

    Examples:

        oval cache table -s runs/umd -o grounding.toml

        oval label umd.parquet -o runs/replay --grounding table:grounding.toml
    """
    try:
        text, counts = table_toml(list(_reader(store).entries()), model)
    except (TableExportError, StoreError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    output.write_text(text, encoding="utf-8")
    typer.echo(
        f"wrote {counts['entries']} entries to {output} ({counts['conflicts']} objects judged both ways, "
        f"{counts['no_parts']} said able with no part named)"
    )
