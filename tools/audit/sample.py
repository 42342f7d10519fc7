"""Deterministic sampling of records: by a hash of (item_id, task), never by a random draw.

The same run and N always give the same sample; a larger N keeps every record a smaller N chose; and a
resumed run keeps the records it already showed (a record's key does not depend on its neighbours).
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence


def record_key(item_id: str, task: str) -> str:
    """A stable hex digest of one record's identity."""
    return hashlib.sha1(f"{item_id}\x1f{task}".encode()).hexdigest()


def sample_indices(item_ids: Sequence[str], tasks: Sequence[str], n: int | None) -> list[int]:
    """Indices of at most `n` records (all when n is None), chosen by smallest key, in input order."""
    if n is not None and n < 0:
        raise ValueError(f"sample size must be >= 0, got {n}")
    idx = list(range(len(item_ids)))
    if n is None or n >= len(idx):
        return idx
    keyed = sorted(idx, key=lambda i: record_key(item_ids[i], tasks[i]))
    return sorted(keyed[:n])
