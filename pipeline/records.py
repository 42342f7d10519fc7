"""Records leaving the last stage: a record that went through every stage still `pending` is `ok`."""

from __future__ import annotations

import pyarrow as pa
import pyarrow.compute as pc

from schemas.record import RECORD_SCHEMA
from schemas.status import Status


def finalize(table: pa.Table) -> pa.Table:
    status = table.column("status")
    done = pc.if_else(pc.equal(status, Status.PENDING.value), Status.OK.value, status)
    return table.set_column(table.schema.get_field_index("status"), RECORD_SCHEMA.field("status"), done)
