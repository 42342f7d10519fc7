"""`oval audit`: the static HTML report of a run."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from storage.errors import RunError
from tools.audit.report import DEFAULT_SAMPLE, build_report
from tools.errors import usage_errors
from tools.progress import ProgressOpt, RunDirArg


def audit(
    out: RunDirArg,
    output: Annotated[
        Path, typer.Option("-o", "--output", help="Report directory to write.", show_default=False)
    ],
    sample: Annotated[
        int,
        typer.Option(
            "--sample", "-n", min=0, help="Show at most N records, chosen by a hash of item_id+task."
        ),
    ] = DEFAULT_SAMPLE,
    all_records: Annotated[
        bool, typer.Option("--all", help="Show every matching record (ignores --sample).")
    ] = False,
    status: Annotated[
        list[str] | None, typer.Option("--status", "-s", help="Only records with this status (repeatable).")
    ] = None,
    task: Annotated[
        list[str] | None, typer.Option("--task", "-t", help="Only records of this task (repeatable).")
    ] = None,
    max_side: Annotated[
        int, typer.Option("--max-side", min=64, help="Longest side of the overlays (px).")
    ] = 640,
    progress: ProgressOpt = True,
    gt: Annotated[
        bool,
        typer.Option("--gt/--no-gt", help="Outline the ground truth (when the manifest has it), with IoU."),
    ] = True,
    sort: Annotated[
        str,
        typer.Option(
            "--sort",
            help="Card order: quality (worst quality.score first; status order when the run has no score), "
            "item, status (failures first) or task.",
        ),
    ] = "quality",
    store: Annotated[
        Path | None,
        typer.Option(
            "--store",
            help="Prompt store to show prompts from [default: OUT/prompt-store, else the store run.json names].",
            show_default=False,
        ),
    ] = None,
) -> None:
    """Write a static HTML review page of a run; open REPORT/index.html from disk.

    The page opens on a grid of overlays, worst quality first, with the
    quality flags as badges and filters. Mark each card accept / reject /
    needs fix (click, or keys a r f and the arrows), add a note, and
    "Download decisions" saves decisions.jsonl for `oval import decisions`.
    Decisions stay in the browser (localStorage) across reloads.

    The summary (records by status, task and object; parts chosen per
    object and task; LLM requests, store hits, tokens; time per stage)
    covers every record. Per record: an overlay (object box, part mask,
    grasps as jaw lines and centre) beside the task, the LLM's choices
    and reasons, every part name tried, status and error. The list is
    filtered by --status/--task and sampled by a hash of item_id+task.

    Examples:

        oval audit runs/umd -o runs/umd/report

        oval audit runs/umd -o fails -s no_part -s no_object --all

        oval audit runs/umd -o report-cut --task cut --sample 50

        oval audit runs/umd -o by-item --sort item --all
    """
    with usage_errors(RunError, ValueError):
        index = build_report(
            out,
            output,
            None if all_records else sample,
            status or (),
            task or (),
            max_side=max_side,
            progress=progress,
            store=store,
            with_gt=gt,
            sort=sort,
        )
    typer.echo(str(index.resolve()))
