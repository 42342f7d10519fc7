"""The `oval` command line. Each tool lives in its own module and registers here."""

from __future__ import annotations

import typer

app = typer.Typer(
    name="oval",
    help="oval-prompt: label robot affordances (object, part mask, grasps) over image corpora.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)

# Sub-commands (one line each; keep this list sorted by name).


def main() -> None:
    app()


if __name__ == "__main__":
    main()
