"""The grounder protocol. Every question depends on names only (task, objects, parts tried), never on
pixels, so answers are cacheable per vocabulary."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

from schemas.status import Status
from stages.registry import Registry
from storage.errors import ItemError


@dataclass
class ObjectChoice:
    objects: list[str]  # the given objects that can do the task, best first; empty = none
    reason: str = ""
    prompt_keys: list[str] = field(default_factory=list)


@dataclass
class PartChoice:
    parts: list[str]  # part names, best first; empty = the grounder has no (more) names
    reason: str = ""
    prompt_keys: list[str] = field(default_factory=list)


class GroundingError(ItemError):
    """The grounder could not answer; `raw` keeps the LLM's unparsed text for the record."""

    def __init__(self, message: str, status: Status = Status.LLM_UNPARSED, raw: str | None = None):
        super().__init__(message, status)
        self.raw = raw


class Grounder(Protocol):
    spec: str
    source: str  # recorded as grounding_source; a hand-written table says so

    def setup(self) -> None: ...

    def choose_objects(self, task: str, objects: list[str]) -> ObjectChoice: ...

    def choose_part(self, task: str, object_name: str) -> PartChoice: ...

    def alternatives(self, task: str, object_name: str, tried: list[str]) -> PartChoice:
        """Other names for the part, excluding `tried`."""
        ...

    def info(self) -> dict[str, Any]: ...


GROUNDERS: Registry[Grounder] = Registry("grounding")
GROUNDERS.register_lazy("table", "stages.ground.table")
GROUNDERS.register_lazy("openai", "stages.ground.openai")
