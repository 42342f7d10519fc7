"""`oval manifest umd|agd20k|folder`: build a manifest from a dataset root or an image folder."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import pyarrow as pa
import typer

from manifests.agd20k import build_agd20k_manifest
from manifests.errors import ManifestError
from manifests.folder import build_folder_manifest, parse_intrinsics
from manifests.io import write_manifest
from manifests.umd import build_umd_manifest
from tools.errors import usage_errors

app = typer.Typer(
    help="""Build a manifest (one Parquet row per work item) from a dataset root or folder.

    Examples:

        oval manifest umd part-affordance-dataset -o umd.parquet

        oval manifest folder shots/ --objects mug,knife -o m.parquet
    """,
    no_args_is_help=True,
)

Out = Annotated[Path, typer.Option("-o", "--out", help="Manifest file to write (.parquet).")]


def _finish(table: pa.Table, out: Path, what: str) -> None:
    if len(table) == 0:
        raise ManifestError(f"{what}: no items found")
    write_manifest(table, out)
    typer.echo(f"{len(table)} items -> {out}")


@app.command("umd")
def umd(
    root: Annotated[Path, typer.Argument(help="UMD root (holds category_split.txt, novel_split.txt, tools/).")],
    out: Out,
    split: Annotated[str, typer.Option(help="category | novel")] = "category",
    subset: Annotated[str, typer.Option(help="train | test | all")] = "all",
) -> None:
    """UMD part-affordance: one row per frame with a label.mat.

    Example: oval manifest umd part-affordance-dataset --split category --subset test -o umd-test.parquet
    """
    with usage_errors():
        _finish(build_umd_manifest(root, split, subset), out, f"UMD {root} ({split}/{subset})")


@app.command("agd20k")
def agd20k(
    root: Annotated[Path, typer.Argument(help="AGD20K root (holds Seen/ and Unseen/).")],
    out: Out,
    split: Annotated[str, typer.Option(help="seen | unseen")] = "seen",
) -> None:
    """AGD20K test set: one row per (image, affordance) that has a GT heatmap.

    Example: oval manifest agd20k AGD20K --split unseen -o agd-unseen.parquet
    """
    with usage_errors():
        _finish(build_agd20k_manifest(root, split), out, f"AGD20K {root} ({split})")


@app.command("folder")
def folder(
    directory: Annotated[Path, typer.Argument(help="Folder of images (searched recursively).")],
    out: Out,
    tasks: Annotated[str, typer.Option(help="Comma-separated tasks, e.g. grasp,cut.")] = "grasp",
    objects: Annotated[str, typer.Option(help="Comma-separated object names to detect.")] = "",
    depth_suffix: Annotated[str, typer.Option(help="Depth image beside each image, e.g. _depth.png.")] = "",
    intrinsics: Annotated[str, typer.Option(help="fx,fy,cx,cy in zero-based pixels.")] = "",
) -> None:
    """A folder of images, optionally with depth beside each.

    Example: oval manifest folder shots/ --objects mug,knife --tasks grasp,cut --depth-suffix _depth.png -o m.parquet
    """
    with usage_errors():
        table = build_folder_manifest(
            directory,
            objects=[o.strip() for o in objects.split(",") if o.strip()],
            tasks=[t.strip() for t in tasks.split(",") if t.strip()],
            depth_suffix=depth_suffix or None,
            intrinsics=parse_intrinsics(intrinsics),
        )
        _finish(table, out, f"folder {directory}")
