"""Looking up the prompts behind a record: its prompt_keys in the run's prompt store (cache/store.py).

The store holds, per key, the messages sent, the raw answer and what was parsed from it. The report
shows them when the store is on this machine; a run without one (a table grounder, a store elsewhere)
still gets its keys listed.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

STORE_DIR = "prompt-store"  # the pipeline's default: OUT/prompt-store


def store_path(out_dir: Path, run_json: dict[str, Any] | None, explicit: Path | None) -> Path | None:
    """The store to read: --store, else OUT/prompt-store, else the run config's grounding store option."""
    if explicit is not None:
        if not Path(explicit).is_dir():
            raise ValueError(f"prompt store not found: {explicit}")
        return Path(explicit)
    candidates = [Path(out_dir) / STORE_DIR]
    opts = ((run_json or {}).get("config") or {}).get("grounding", {}).get("options") or {}
    if isinstance(opts, dict) and isinstance(opts.get("store"), str) and opts["store"] not in ("", "none"):
        candidates.append(Path(opts["store"]))
    return next((p for p in candidates if p.is_dir()), None)


class PromptLookup:
    """Read-only access to a prompt store's entries by key (the directory must exist)."""

    def __init__(self, path: Path):
        from cache.store import PromptStore  # only when a store is there: opening one creates its files

        self.path = Path(path)
        self._store = PromptStore(self.path)
        self.found = 0
        self.missed = 0

    def get(self, key: str) -> dict[str, Any] | None:
        entry = self._store.get(key)
        if entry is None:
            self.missed += 1
        else:
            self.found += 1
        return entry

    def close(self) -> None:
        self._store.close()


def entry_view(entry: dict[str, Any]) -> dict[str, Any]:
    """What a card shows of an entry: kind, model, the messages, the answer, parsed names and reason."""
    request = entry.get("request") or {}
    parsed = entry.get("parsed") or {}
    usage = entry.get("usage") or {}
    return {
        "kind": entry.get("kind"),
        "model": request.get("model"),
        "messages": [
            (str(m.get("role")), str(m.get("content")))
            for m in request.get("messages") or []
            if isinstance(m, dict)
        ],
        "answer": entry.get("answer"),
        "names": parsed.get("names") or [],
        "reason": parsed.get("reason"),
        "tokens": (usage.get("prompt_tokens"), usage.get("completion_tokens")),
        "followup": bool(entry.get("followup")),
    }
