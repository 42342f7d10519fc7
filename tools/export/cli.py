"""`oval export <format>`: one sub-command per exporter module."""

from __future__ import annotations

import typer

from tools.export.coco import coco
from tools.export.contact_graspnet import contact_graspnet
from tools.export.graspnet import graspnet
from tools.export.label_studio import label_studio

app = typer.Typer(help="Export a run's records to other formats.", no_args_is_help=True)

app.command("coco")(coco)
app.command("graspnet")(graspnet)
app.command("contact-graspnet")(contact_graspnet)
app.command("label-studio")(label_studio)
