"""The `oval` command line. Each tool lives in its own module and registers here."""

from __future__ import annotations

import typer

from cache.cli import cache_app
from tools.audit.cli import audit
from tools.export.cli import app as export_app
from tools.label_cli import label_command
from tools.manifest_cli import app as manifest_app
from tools.presets_cli import presets_command
from tools.review.cli import app as import_app
from tools.score.cli import score_app
from tools.synth.cli import app as synth_app

app = typer.Typer(
    name="oval",
    help="oval-prompt: label robot affordances (object, part mask, grasps) over image corpora.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)

# Sub-commands, one line each, sorted by name.
app.command("audit")(audit)
app.add_typer(cache_app, name="cache")
app.add_typer(export_app, name="export")
app.add_typer(import_app, name="import")
app.command("label")(label_command)
app.add_typer(manifest_app, name="manifest")
app.command("presets")(presets_command)
app.add_typer(score_app, name="score")
app.add_typer(synth_app, name="synth")


def main() -> None:
    app()


if __name__ == "__main__":
    main()
