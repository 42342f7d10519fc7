"""A segmenter plugin (`tests.helpers.failing_segmenter:WHAT`) whose model cannot load: setup() raises the
SpecError a missing checkpoint gives. Its `make` takes no run context, as an older plugin's would."""

from __future__ import annotations

from typing import Any

from stages.base import Resources
from storage.errors import SpecError


class FailingSegmenter:
    resources = Resources(num_cpus=0.25, batch_size=4)

    def __init__(self, what: str):
        self.spec = f"tests.helpers.failing_segmenter:{what}"
        self.what = what

    def setup(self) -> None:
        raise SpecError(f"[segmenter] cannot load {self.what!r}")

    def segment(self, requests: list) -> list:
        raise AssertionError("never called: setup failed")

    def info(self) -> dict[str, Any]:
        return {"spec": self.spec}


def make(arg: str, **options: Any) -> FailingSegmenter:
    if options:
        raise SpecError(f"[segmenter] unknown key {sorted(options)[0]!r} for the failing test segmenter")
    return FailingSegmenter(arg)
