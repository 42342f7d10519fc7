"""The thin adapter that runs a plain stage as a Ray Data actor: Arrow batch in, Arrow batch out."""

from __future__ import annotations

from collections.abc import Callable

import pyarrow as pa

from schemas.record import records_table
from stages.base import Stage


class StageActor:
    """Builds its stage and loads its models once per actor; every batch after that is only work."""

    def __init__(self, build: Callable[[], Stage]):
        self.stage = build()
        self.stage.setup()

    def __call__(self, batch: pa.Table) -> pa.Table:
        return records_table(self.stage(batch.to_pylist()))


def named_actor_class(stage_name: str) -> type:
    """A StageActor subclass named after the stage, so Ray's dashboards and logs say which it is."""
    cls_name = "".join(part.capitalize() for part in stage_name.split("_")) + "Stage"
    return type(cls_name, (StageActor,), {"__module__": __name__})
