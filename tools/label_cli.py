"""`oval label`: run the pipeline over a manifest."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from pipeline.config import load_config
from pipeline.run import label
from pipeline.summary import exit_code, format_summary
from storage.errors import RunError
from tools.errors import usage_errors
from tools.progress import ProgressOpt


def _overrides(**flags: Any) -> dict[str, dict[str, Any]]:
    """Command-line flags as config overrides (a flag left out overrides nothing)."""
    where = {
        "workers": ("run", "workers"),
        "limit": ("run", "limit"),
        "batch_size": ("run", "batch_size"),
        "ray_address": ("run", "ray_address"),
        "detector": ("detector", "backend"),
        "segmenter": ("segmenter", "backend"),
        "grounding": ("grounding", "backend"),
        "mode": ("grounding", "mode"),
        "max_reprompts": ("grounding", "max_reprompts"),
        "grasp": ("grasp", "backend"),
    }
    out: dict[str, dict[str, Any]] = {}
    for flag, value in flags.items():
        if value is not None:
            section, key = where[flag]
            out.setdefault(section, {})[key] = value
    return out


def label_command(
    manifest: Annotated[str, typer.Argument(help="Manifest (.parquet, .csv or .jsonl; a URI such as "
                                               "s3://bucket/m.parquet in object storage, Parquet only).")],
    out: Annotated[str, typer.Option("-o", "--out", help="Output folder (records/, run.json).")],
    config: Annotated[Path | None, typer.Option("--config", "-c", help="run.toml")] = None,
    preset: Annotated[str | None, typer.Option(help="A shipped preset (see `oval presets`).")] = None,
    resume: Annotated[bool, typer.Option(help="Continue a run in OUT: only missing records are made.")] = False,
    ray_address: Annotated[str | None, typer.Option(help="Ray cluster (default: RAY_ADDRESS, else local).")] = None,
    workers: Annotated[int | None, typer.Option(help="Actors per stage.")] = None,
    limit: Annotated[int | None, typer.Option(help="Only the first N manifest items.")] = None,
    batch_size: Annotated[int | None, typer.Option(help="Manifest rows per block.")] = None,
    detector: Annotated[str | None, typer.Option(help="Detector spec: gt, owlv2:ID, grounding-dino:ID.")] = None,
    segmenter: Annotated[str | None, typer.Option(help="Segmenter spec, e.g. gt, sam:facebook/sam-vit-base.")] = None,
    grounding: Annotated[str | None, typer.Option(help="table:builtin, table:F.toml or openai:MODEL.")] = None,
    mode: Annotated[str | None, typer.Option(
        help="Grounding mode: full | no_reprompt | vlm_only | no_whole_object_check.")] = None,
    max_reprompts: Annotated[int | None, typer.Option(help="Re-prompt rounds when a part gives no mask.")] = None,
    grasp: Annotated[str | None, typer.Option(help="Grasp planner: antipodal | none.")] = None,
    retry: Annotated[str | None, typer.Option(
        help="With --resume: label again the records of these statuses, comma-separated (e.g. llm_error after "
             "an outage); their old records are removed from OUT's shards.")] = None,
    progress: ProgressOpt = True,
    strict: Annotated[
        bool, typer.Option("--strict", help="Exit 1 when any record is not ok (no_object, no_grasp, ... too).")
    ] = False,
) -> None:
    """Label every (item, task) of MANIFEST into OUT/records/*.parquet.

    Exit codes (every record in OUT counts, resumed ones too):

      0  the run completed and no record has status error, llm_error or bad_input

      1  some record has one of those (the run went on; see its status and error);
         with --strict, some record is not ok (no_object, no_part, no_grasp, ...)

      2  a usage or input error (named on stderr)

    Examples:

      oval label umd.parquet -o out/ --detector gt --segmenter gt --grounding table:builtin

      oval label umd.parquet -o out/ --preset oval-prompt --workers 4

      oval label umd.parquet -o out/ --resume

      oval label umd.parquet -o out/ --resume --retry llm_error

      oval label umd.parquet -o out/ --strict
    """
    flags = dict(
        workers=workers, limit=limit, batch_size=batch_size, ray_address=ray_address, detector=detector,
        segmenter=segmenter, grounding=grounding, mode=mode, max_reprompts=max_reprompts, grasp=grasp,
    )
    with usage_errors(RunError):
        base = None
        if preset:
            from pipeline.presets import load_preset

            base = load_preset(preset)
        cfg = load_config(config, _overrides(**flags), base=base)
        statuses = frozenset(filter(None, (s.strip() for s in (retry or "").split(","))))
        if retry is not None and not statuses:
            raise RunError("--retry needs statuses, e.g. --retry llm_error,error")
        summary = label(manifest, out, cfg, resume=resume, progress=progress, retry=statuses)
    typer.echo(format_summary(summary))
    raise typer.Exit(exit_code(summary["records"], strict=strict))
