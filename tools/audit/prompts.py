"""Looking up the prompts behind a record: its prompt_keys in the run's prompt store (cache/store.py).

The store holds, per key, the messages sent, the raw answer and what was parsed from it. The report
shows them when the store is on this machine; a run without one (a table grounder, a store elsewhere)
still gets its keys listed.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from storage.objects import ObjectPath

STORE_DIR = "prompt-store"  # the pipeline's default: OUT/prompt-store
STORE_DB = "cache.db"  # a directory is a store when it holds this file (cache/store.py DB_FILE)


def store_path(out_dir: Path | ObjectPath, run_json: dict[str, Any] | None, explicit: Path | None) -> Path | None:
    """The store to read: --store, else OUT/prompt-store, else the store run.json says the run used (its
    `grounding.store`: the user-level shared store by default), else the run config's store option.

    A run in object storage has no OUT/prompt-store (a store is a database file on one machine's disk:
    such a run used the user-level store, pipeline/run.py), so only the other places are looked at."""
    if explicit is not None:
        if not (Path(explicit) / STORE_DB).is_file():
            raise ValueError(f"prompt store not found: {explicit} (no {STORE_DB})")
        return Path(explicit)
    candidates = [] if isinstance(out_dir, ObjectPath) else [Path(out_dir) / STORE_DIR]
    used = ((run_json or {}).get("grounding") or {}).get("store")
    if isinstance(used, str) and used:
        candidates.append(Path(used))
    opts = ((run_json or {}).get("config") or {}).get("grounding", {}).get("options") or {}
    if isinstance(opts, dict) and isinstance(opts.get("store"), str) and opts["store"] not in ("", "none"):
        candidates.append(Path(opts["store"]))
    return next((p for p in candidates if (p / STORE_DB).is_file()), None)


class PromptLookup:
    """Read-only access to a prompt store's entries by key: the store is opened read-only (it is never
    created or changed), and a store holding rows oval never writes (pickles) is refused (StoreError)."""

    def __init__(self, path: Path):
        from cache.store import StoreReader

        self.path = Path(path)
        self._store = StoreReader(self.path)
        self.found = 0
        self.missed = 0

    def get(self, key: str) -> dict[str, Any] | None:
        entry = self._store.get(key, verify=True)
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
