"""The Ray Data plan: manifest blocks -> one actor pool per stage -> record batches for the writer."""

from __future__ import annotations

from collections.abc import Iterator
from functools import partial
from pathlib import Path

import pyarrow as pa
import ray

from pipeline.actors import named_actor_class
from pipeline.build import build_stage, stage_names
from pipeline.config import RunConfig
from stages.base import Resources


def manifest_blocks(items: pa.Table, rows_per_block: int) -> list[pa.Table]:
    """Explicit blocks: Ray Data's default of one block per row is slow for small rows."""
    return [items.slice(i, rows_per_block) for i in range(0, len(items), rows_per_block)]


def build_dataset(items: pa.Table, config: RunConfig, out: Path, resources: dict[str, Resources]) -> ray.data.Dataset:
    ds = ray.data.from_arrow(manifest_blocks(items, config.run.batch_size))
    for name in stage_names(config):
        res = resources[name]
        ds = ds.map_batches(
            named_actor_class(name),
            fn_constructor_args=(partial(build_stage, name, config, out),),
            batch_format="pyarrow",
            batch_size=res.batch_size,
            compute=ray.data.ActorPoolStrategy(min_size=1, max_size=config.run.workers),
            num_cpus=res.num_cpus,
            num_gpus=res.num_gpus,
        )
    return ds


def record_batches(ds: ray.data.Dataset) -> Iterator[pa.Table]:
    yield from ds.iter_batches(batch_format="pyarrow", batch_size=None)
