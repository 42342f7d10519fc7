"""The prompt store: accepted LLM answers on disk (diskcache/SQLite), keyed by what was asked.

key = sha256 of the canonical JSON of {model, messages, params (sampling), response_format,
template_version}. Nothing else enters the key: no API key, no base URL, no time. Only answers that
parsed are stored (the grounder calls `put` after parsing), so a rerun replays them and never a failure.

An entry is a JSON object (stored as text, so that export/import and other languages can read it):
  key, request (the keyed fields), kind (objects | part | alternatives), question (task, objects /
  object, tried), answer (the raw text), parsed (names, reason), usage, time, seconds, followup.

diskcache's `Cache` is process-safe on one machine (not on NFS); a busy database makes a writer wait
(`timeout_s`) instead of dropping the write as `FanoutCache` would.
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import diskcache

ENTRY_VERSION = 1
REQUEST_KEYS = ("model", "messages", "params", "response_format", "template_version")
KINDS = ("objects", "part", "alternatives")


class StoreError(ValueError):
    """A store entry or an import line is malformed; the message says where."""


def canonical_json(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=False, allow_nan=False)


def request_key(request: dict[str, Any]) -> str:
    """The digest of the keyed fields of a request (extra fields are an error, so nothing leaks in)."""
    extra = set(request) - set(REQUEST_KEYS)
    if extra:
        raise StoreError(f"request has fields that must not be keyed: {sorted(extra)}")
    keyed = {k: request.get(k) for k in REQUEST_KEYS}
    return hashlib.sha256(canonical_json(keyed).encode()).hexdigest()


def make_request(model: str, messages: list[dict[str, str]], params: dict[str, Any],
                 response_format: dict[str, Any] | None, template_version: str) -> dict[str, Any]:
    return {
        "model": model,
        "messages": messages,
        "params": params,
        "response_format": response_format,
        "template_version": template_version,
    }


def validate_entry(entry: Any, where: str) -> dict[str, Any]:
    """Check an entry's shape and that its key is the digest of its request."""
    if not isinstance(entry, dict):
        raise StoreError(f"{where}: entry is not a JSON object")
    for k in ("key", "request", "kind", "question", "answer", "parsed"):
        if k not in entry:
            raise StoreError(f"{where}: entry has no {k!r}")
    if entry["kind"] not in KINDS:
        raise StoreError(f"{where}: kind {entry['kind']!r} is not one of {KINDS}")
    if not isinstance(entry["request"], dict):
        raise StoreError(f"{where}: 'request' is not an object")
    try:
        key = request_key(entry["request"])
    except (TypeError, ValueError) as exc:
        raise StoreError(f"{where}: request cannot be keyed: {exc}") from exc
    if key != entry["key"]:
        raise StoreError(f"{where}: key {str(entry['key'])[:16]}... is not the digest of its request")
    parsed = entry["parsed"]
    if not isinstance(parsed, dict) or not isinstance(parsed.get("names"), list):
        raise StoreError(f"{where}: 'parsed' has no list 'names'")
    if not isinstance(entry["answer"], str):
        raise StoreError(f"{where}: 'answer' is not text")
    return entry


class PromptStore:
    """A directory of accepted answers. Open one per process; it is safe across threads and processes."""

    def __init__(self, path: str | Path, timeout_s: float = 60.0):
        self.path = Path(path)
        self.path.mkdir(parents=True, exist_ok=True)
        # eviction off: a store is a record of decisions, not a best-effort cache.
        self._cache = diskcache.Cache(str(self.path), timeout=timeout_s, eviction_policy="none",
                                      size_limit=2**62)

    def __len__(self) -> int:
        return len(self._cache)

    def __contains__(self, key: str) -> bool:
        return key in self._cache

    def get(self, key: str, verify: bool = False) -> dict[str, Any] | None:
        """The entry, or None. A damaged entry is a miss (asked again, rewritten). `verify` also
        recomputes the key from the entry's request (import and export always do)."""
        raw = self._cache.get(key)
        if raw is None:
            return None
        try:
            entry = json.loads(raw)
            if entry.get("key") != key:
                return None
            if verify:
                return validate_entry(entry, f"{self.path} key {key[:16]}")
            return entry if isinstance(entry.get("parsed", {}).get("names"), list) else None
        except (ValueError, AttributeError, StoreError):
            return None

    def put(self, entry: dict[str, Any]) -> None:
        entry = validate_entry(entry, "new entry")
        self._cache.set(entry["key"], canonical_json(entry), retry=True)

    def entries(self) -> Iterator[dict[str, Any]]:
        """Every entry that validates (its key is the digest of its request)."""
        for key in list(self._cache.iterkeys()):
            e = self.get(key, verify=True)
            if e is not None:
                yield e

    def clear(self) -> int:
        n = len(self._cache)
        self._cache.clear(retry=True)
        return n

    def close(self) -> None:
        self._cache.close()

    # -- export / import -------------------------------------------------------------------------------

    def export_jsonl(self, path: str | Path) -> int:
        n = 0
        with open(path, "w", encoding="utf-8") as fh:
            for e in sorted(self.entries(), key=lambda e: e["key"]):
                fh.write(canonical_json(e) + "\n")
                n += 1
        return n

    def import_jsonl(self, path: str | Path, overwrite: bool = False) -> tuple[int, int]:
        """(added, skipped). Every line is checked before anything is written; a bad line names itself."""
        entries = []
        with open(path, encoding="utf-8") as fh:
            for lineno, line in enumerate(fh, start=1):
                if not line.strip():
                    continue
                where = f"{path}:{lineno}"
                try:
                    obj = json.loads(line)
                except json.JSONDecodeError as exc:
                    raise StoreError(f"{where}: not JSON ({exc.msg})") from exc
                entries.append(validate_entry(obj, where))
        added = skipped = 0
        for e in entries:
            if not overwrite and e["key"] in self._cache:
                skipped += 1
                continue
            self.put(e)
            added += 1
        return added, skipped

    def stats(self) -> dict[str, Any]:
        kinds = dict.fromkeys(KINDS, 0)
        prompt = completion = followups = 0
        models: dict[str, int] = {}
        for e in self.entries():
            kinds[e["kind"]] += 1
            usage = e.get("usage") or {}
            prompt += int(usage.get("prompt_tokens", 0))
            completion += int(usage.get("completion_tokens", 0))
            followups += bool(e.get("followup"))
            m = str(e["request"].get("model"))
            models[m] = models.get(m, 0) + 1
        return {
            "entries": sum(kinds.values()),
            "by_kind": kinds,
            "models": models,
            "prompt_tokens": prompt,
            "completion_tokens": completion,
            "followups": followups,
            "bytes": int(self._cache.volume()),
        }


def new_entry(request: dict[str, Any], kind: str, question: dict[str, Any], answer: str,
              names: list[str], reason: str, usage: dict[str, int] | None = None,
              seconds: float = 0.0, followup: bool = False) -> dict[str, Any]:
    return {
        "v": ENTRY_VERSION,
        "key": request_key(request),
        "request": request,
        "kind": kind,
        "question": question,
        "answer": answer,
        "parsed": {"names": list(names), "reason": reason},
        "usage": dict(usage or {}),
        "time": time.time(),
        "seconds": round(seconds, 6),
        "followup": followup,
    }
