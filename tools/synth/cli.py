"""`oval synth ...`: write synthetic data sets."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from tools.progress import ProgressOpt, progress_bar

app = typer.Typer(
    help="""Write synthetic data sets in public layouts.

    Examples:

        oval synth umd data/synth-umd -n 34
    """,
    no_args_is_help=True,
)


@app.command("umd")
def umd(
    out: Annotated[Path, typer.Argument(help="Output root (gets tools/, category_split.txt, novel_split.txt).")],
    scenes: Annotated[int, typer.Option("--scenes", "-n", min=1,
                                        help="Total frames, dealt round-robin over tool dirs.")] = 34,
    seed: Annotated[int, typer.Option("--seed", "-s", min=0, help="Same seed, same files.")] = 0,
    categories: Annotated[str, typer.Option("--categories", "-c",
                                            help="Comma-separated UMD categories (default: all 17).")] = "",
    depth_noise: Annotated[bool, typer.Option("--depth-noise/--no-depth-noise",
                                              help="Kinect-like axial depth noise.")] = True,
    progress: ProgressOpt = True,
    workers: Annotated[int, typer.Option("--workers", "-j", min=1,
                                         help="Render in this many processes (same files; pays off for "
                                              "hundreds of frames on an idle machine).")] = 1,
    overwrite: Annotated[bool, typer.Option("--overwrite",
                                            help="Write into a non-empty OUT (files of the same names are "
                                                 "replaced, the split files rewritten).")] = False,
) -> None:
    """Procedural tools with part-affordance labels, ray-cast at UMD's intrinsics, in UMD's file layout.

    Examples:

        oval synth umd data/synth-umd -n 34 --seed 0

        oval synth umd data/knives -n 8 --categories knife,saw --no-depth-noise

        oval manifest umd data/synth-umd -o synth.parquet
    """
    from tools.errors import usage_errors
    from tools.synth.umd import check_out_dir, resolve_categories, synth_umd

    with usage_errors():
        check_out_dir(out, overwrite)

    try:
        cats = resolve_categories(categories.split(",")) if categories.strip() else None
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--categories") from exc
    with progress_bar(desc="synth umd", unit="frame", total=scenes, enabled=progress) as bar:
        paths = synth_umd(out, scenes, seed, cats, depth_noise=depth_noise, workers=workers,
                          progress=lambda done, total, path: bar.update(done - bar.n))
    dirs = sorted({p.parent.name for p in paths})
    typer.echo(f"wrote {len(paths)} frames in {len(dirs)} tool dirs under {out / 'tools'}; "
               f"splits: {out / 'category_split.txt'}, {out / 'novel_split.txt'}")
