"""The run's progress bar over records (tqdm on stderr), drawn so that its final line appears once."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import IO

from tqdm import tqdm


@contextmanager
def record_bar(total: int, show: bool, file: IO[str] | None = None) -> Iterator[Callable[[int], None]]:
    """Yields `advance(n)`. The bar's last state is drawn when it closes; the update that reaches the
    total is not drawn itself, or a log would show the finished bar twice. Nothing to do, no bar."""
    with tqdm(
        total=total, desc="labelling", unit="rec", disable=not show or total == 0, dynamic_ncols=True, file=file
    ) as bar:

        def advance(n: int) -> None:
            if bar.n + n >= total:
                bar.n += n
            else:
                bar.update(n)

        yield advance
