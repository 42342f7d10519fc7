"""`table:FILE` / `table:builtin`: grounding replayed from a TOML table, no LLM.

Format: optional top-level `source = "..."` and `[[entry]]` tables with `object` (or "*" for any object),
`task`, `parts` (best first; the rest are the alternatives), `reason`, `can_do` (default true).
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from stages.ground.base import GROUNDERS, ObjectChoice, PartChoice
from storage.errors import SpecError

BUILTIN = "builtin"
_ENTRY_KEYS = {"object", "task", "parts", "reason", "can_do"}


@dataclass(frozen=True)
class TableEntry:
    object: str
    task: str
    parts: tuple[str, ...]
    reason: str
    can_do: bool


def load_table(source: str) -> tuple[dict[tuple[str, str], TableEntry], str]:
    """Entries keyed by (object, task), and the table's provenance text."""
    if source in ("", BUILTIN):
        text = resources.files("stages.ground").joinpath("builtin_table.toml").read_text()
        where = "builtin"
    else:
        path = Path(source)
        if not path.is_file():
            raise SpecError(f"grounding table not found: {path}")
        text, where = path.read_text(), str(path)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SpecError(f"grounding table {where}: {exc}") from exc
    entries: dict[tuple[str, str], TableEntry] = {}
    for n, raw in enumerate(data.get("entry", []), start=1):
        unknown = set(raw) - _ENTRY_KEYS
        if unknown:
            raise SpecError(f"grounding table {where}: entry {n}: unknown key {sorted(unknown)[0]!r}")
        try:
            entry = TableEntry(
                object=str(raw["object"]),
                task=str(raw["task"]),
                parts=tuple(str(p) for p in raw.get("parts", [])),
                reason=str(raw.get("reason", "")),
                can_do=bool(raw.get("can_do", True)),
            )
        except KeyError as exc:
            raise SpecError(f"grounding table {where}: entry {n}: missing key {exc.args[0]!r}") from exc
        if entry.can_do and not entry.parts:
            raise SpecError(f"grounding table {where}: entry {n} ({entry.object}, {entry.task}): no parts")
        entries[(entry.object, entry.task)] = entry
    label = data.get("source", "")
    return entries, f"table:{where}" + (f" ({label})" if label else "")


class TableGrounder:
    def __init__(self, spec: str, table: str):
        self.spec = spec
        self._table_arg = table
        self.entries, self.source = load_table(table)

    def setup(self) -> None:
        pass

    def prefetch(self, calls: list[tuple[str, tuple]]) -> None:
        pass  # every answer is a dict lookup

    def close(self) -> None:
        pass

    def _entry(self, task: str, object_name: str) -> TableEntry | None:
        return self.entries.get((object_name, task)) or self.entries.get(("*", task))

    def choose_objects(self, task: str, objects: list[str]) -> ObjectChoice:
        chosen = [o for o in objects if (e := self._entry(task, o)) is not None and e.can_do]
        if not chosen:
            return ObjectChoice([], f"the table has no entry that lets any of {objects} {task}")
        return ObjectChoice(chosen, self._entry(task, chosen[0]).reason)

    def choose_part(self, task: str, object_name: str) -> PartChoice:
        entry = self._entry(task, object_name)
        if entry is None or not entry.can_do:
            return PartChoice([], f"the table has no part of {object_name} for {task}")
        return PartChoice([entry.parts[0]], entry.reason)

    def alternatives(self, task: str, object_name: str, tried: list[str]) -> PartChoice:
        entry = self._entry(task, object_name)
        if entry is None:
            return PartChoice([], "no table entry")
        rest = [p for p in entry.parts if p not in tried]
        return PartChoice(rest[:1], entry.reason if rest else "the table has no more names")

    def info(self) -> dict[str, Any]:
        return {"spec": self.spec, "source": self.source, "entries": len(self.entries)}


@GROUNDERS.register("table")
def make(arg: str, **options: Any) -> TableGrounder:
    options.pop("batch_size", None)  # read by the pipeline, not the backend
    if options:
        raise SpecError(f"[grounding] unknown key {sorted(options)[0]!r} for the table grounder")
    return TableGrounder(f"table:{arg or BUILTIN}", arg or BUILTIN)
