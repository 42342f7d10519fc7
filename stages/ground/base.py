"""The grounder protocol. Every question depends on names only (task, objects, parts tried), never on
pixels, so answers are cacheable per vocabulary."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

from schemas.status import Status
from stages.base import error_line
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


MAX_RAW_BYTES = 8 * 1024  # of the LLM's text kept in a record's llm_raw


def cap_raw(raw: str | None) -> str | None:
    """`raw` within MAX_RAW_BYTES (UTF-8), marked when cut."""
    if raw is None:
        return None
    data = raw.encode("utf-8", "surrogatepass")
    if len(data) <= MAX_RAW_BYTES:
        return raw
    mark = f"\n[... truncated: {len(data)} bytes in all]"
    return data[: MAX_RAW_BYTES - len(mark.encode())].decode("utf-8", "ignore") + mark


class GroundingError(ItemError):
    """The grounder could not answer; `raw` keeps the LLM's unparsed text for the record (at most 8 KiB)."""

    def __init__(self, message: str, status: Status = Status.LLM_UNPARSED, raw: str | None = None):
        super().__init__(error_line(message), status)
        self.raw = cap_raw(raw)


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
