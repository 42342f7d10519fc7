"""Compact sets of record keys: 16 bytes per (item_id, task), not a Python tuple of two strings each.

A run's driver holds the keys of every record already written (for `--resume`) and the item ids of a
manifest (to refuse a duplicate); at ten million items tuples of strings would take gigabytes. Each key
is kept as its 128-bit BLAKE2b digest in one sorted numpy array (two uint64 fields). Two distinct keys
share a digest with odds of about n^2 / 2^129 (1e-25 at ten million keys), far below any disk's error rate.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable

import numpy as np

DIGEST = np.dtype([("hi", "<u8"), ("lo", "<u8")])


def digests(keys: Iterable[str]) -> np.ndarray:
    """The 128-bit digest of each string, in order."""
    raw = b"".join(hashlib.blake2b(k.encode("utf-8"), digest_size=16).digest() for k in keys)
    return np.frombuffer(raw, dtype=DIGEST).copy()


def key_digests(item_ids: Iterable[str], tasks: Iterable[str]) -> np.ndarray:
    """The digest of each (item_id, task); the id's length leads, so no two pairs spell the same text."""
    return digests(f"{len(i)}:{i}{t}" for i, t in zip(item_ids, tasks, strict=True))


class KeySet:
    """An immutable set of digests with vectorised membership."""

    def __init__(self, parts: Iterable[np.ndarray] = ()):
        arrays = [p for p in parts if len(p)]
        self._sorted = np.unique(np.concatenate(arrays)) if arrays else np.empty(0, DIGEST)

    def __len__(self) -> int:
        return len(self._sorted)

    @property
    def nbytes(self) -> int:
        return self._sorted.nbytes

    def contains(self, found: np.ndarray) -> np.ndarray:
        """A bool per digest of `found`: is it in the set."""
        if not len(self._sorted) or not len(found):
            return np.zeros(len(found), dtype=bool)
        at = np.minimum(np.searchsorted(self._sorted, found), len(self._sorted) - 1)
        return self._sorted[at] == found


def repeated(found: np.ndarray) -> np.ndarray:
    """The digests that occur more than once in `found`."""
    if not len(found):
        return found
    values, counts = np.unique(found, return_counts=True)
    return values[counts > 1]
