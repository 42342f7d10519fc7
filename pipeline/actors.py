"""The thin adapter that runs a plain stage as a Ray Data actor: Arrow batch in, Arrow batch out."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import pyarrow as pa

from schemas.record import records_table
from stages.base import Stage


class StageActor:
    """Builds its stages and loads their models once per actor; every batch after that is only work.

    Usually one stage; consecutive CPU-only stages may share one actor (see plan.stage_groups), which
    saves a round trip through the object store and lets them share the decoded-file cache.
    """

    def __init__(self, builds: Sequence[Callable[[], Stage]]):
        self.stages = [build() for build in builds]
        for stage in self.stages:
            stage.setup()

    def __call__(self, batch: pa.Table) -> pa.Table:
        rows = batch.to_pylist()
        for stage in self.stages:
            rows = stage(rows)
        return records_table(rows)


def named_actor_class(stage_names: Sequence[str]) -> type:
    """A StageActor subclass named after its stages, so Ray's dashboards and logs say which it is."""
    cls_name = "".join(name.capitalize() for name in stage_names) + "Stage"
    return type(cls_name, (StageActor,), {"__module__": __name__})
