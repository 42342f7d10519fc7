"""One grounder per run under Ray: a named actor in front of the prompt store, and a per-worker proxy.

Every stage worker gets a `RemoteGrounder(handle)`. It memoises answers for its worker; a question it has
not seen goes to the `GrounderActor`, a threaded actor that hosts the one real grounder (built from the
spec and options) and coalesces concurrent identical questions, so N workers asking the same thing cause
one grounder call, and so at most one LLM request per distinct prompt in the run.
"""

from __future__ import annotations

import os
from typing import Any

import ray
from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

from cache.coalesce import Coalescer
from schemas.status import Status
from stages.ground.base import GroundingError, ObjectChoice, PartChoice

METHODS = ("choose_objects", "choose_part", "alternatives")
MAX_CONCURRENCY = 32


def actor_name(run_name: str) -> str:
    return f"oval-grounder-{run_name}"


def _question_key(method: str, args: tuple) -> tuple:
    """Hashable: lists (objects, names tried) become tuples; order is kept (it can matter to a grounder)."""
    return (method, *(tuple(a) if isinstance(a, list) else a for a in args))


def _driver_env(options: dict[str, Any]) -> dict[str, str]:
    """The grounder's environment variables as the driver sees them (the API key, OPENAI_BASE_URL): Ray
    workers may have been started before they were set, or run on other nodes. They travel as an actor
    argument, never in options, a config or a file."""
    names = {str(options.get("api_key_env") or "OPENAI_API_KEY"), "OPENAI_BASE_URL"}
    return {n: os.environ[n] for n in sorted(names) if os.environ.get(n)}


@ray.remote(num_cpus=0, max_concurrency=MAX_CONCURRENCY)
class GrounderActor:
    def __init__(self, spec: str, options: dict[str, Any], env: dict[str, str] | None = None):
        from stages.ground.base import GROUNDERS

        for name, value in (env or {}).items():
            os.environ[name] = value  # this actor's own process only
        self.grounder = GROUNDERS.create(spec, **options)
        self.grounder.setup()
        self.coalescer = Coalescer()
        self.calls = 0

    def describe(self) -> dict[str, Any]:
        return {"spec": self.grounder.spec, "source": self.grounder.source, "info": self.grounder.info()}

    def ask(self, method: str, *args: Any) -> tuple:
        """("ok", choice) or ("error", message, status, raw): a GroundingError crosses back intact."""
        if method not in METHODS:
            raise ValueError(f"unknown grounder method {method!r}")
        self.calls += 1
        fn = getattr(self.grounder, method)
        try:
            return ("ok", self.coalescer.run(_question_key(method, args), lambda: fn(*args)))
        except GroundingError as exc:
            return ("error", str(exc), exc.status.value, exc.raw)

    def usage(self) -> dict[str, int]:
        usage = getattr(self.grounder, "usage", None)
        out = dict(usage()) if callable(usage) else {}
        out["actor_calls"] = self.calls
        out["actor_coalesced"] = self.coalescer.coalesced
        return out

    def close(self) -> None:
        close = getattr(self.grounder, "close", None)
        if callable(close):
            close()


def start_grounder_actor(run_name: str, spec: str, options: dict[str, Any]) -> Any:
    """The run's grounder actor (created, or joined when it exists); waits until the grounder is built,
    so a bad spec or option fails here, in the driver."""
    # On the driver's node: the prompt store is a local SQLite folder (never on NFS), next to OUT.
    here = NodeAffinitySchedulingStrategy(node_id=ray.get_runtime_context().get_node_id(), soft=False)
    handle = GrounderActor.options(name=actor_name(run_name), get_if_exists=True, scheduling_strategy=here).remote(
        spec, options, _driver_env(options)
    )
    ray.get(handle.describe.remote())
    return handle


def stop_grounder_actor(handle: Any) -> dict[str, int]:
    """Final usage counters, then the actor is closed and killed."""
    usage = ray.get(handle.usage.remote())
    ray.get(handle.close.remote())
    ray.kill(handle)
    return usage


def _copy(choice: ObjectChoice | PartChoice) -> ObjectChoice | PartChoice:
    """A copy the caller may change without changing the memo."""
    if isinstance(choice, ObjectChoice):
        return ObjectChoice(list(choice.objects), choice.reason, list(choice.prompt_keys))
    return PartChoice(list(choice.parts), choice.reason, list(choice.prompt_keys))


class RemoteGrounder:
    """The Grounder protocol over the run's actor, with a per-worker memo (dropped when pickled)."""

    def __init__(self, handle: Any):
        self._handle = handle
        d = ray.get(handle.describe.remote())
        self.spec: str = d["spec"]
        self.source: str = d["source"]
        self._info: dict[str, Any] = d["info"]
        self._memo: dict[tuple, Any] = {}
        self.memo_hits = 0

    def __getstate__(self) -> dict[str, Any]:
        return {"_handle": self._handle, "spec": self.spec, "source": self.source, "_info": self._info}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._memo, self.memo_hits = {}, 0

    def setup(self) -> None:
        pass

    def _call(self, method: str, *args: Any) -> Any:
        key = _question_key(method, args)
        hit = self._memo.get(key)
        if hit is None:
            hit = ray.get(self._handle.ask.remote(method, *args))
            if hit[0] == "ok" or hit[2] == Status.LLM_UNPARSED.value:
                self._memo[key] = hit
        else:
            self.memo_hits += 1
        if hit[0] == "ok":
            return _copy(hit[1])
        raise GroundingError(hit[1], Status(hit[2]), hit[3])

    def prefetch(self, calls: list[tuple[str, tuple]]) -> None:
        """Ask many questions at once (e.g. every distinct question of a batch): one actor call each, all
        in flight together, answers into the memo. Errors are kept or dropped as in `_call`; the later
        call raises them."""
        todo: dict[tuple, Any] = {}
        for method, args in calls:
            if method not in METHODS:
                raise ValueError(f"unknown grounder method {method!r}")
            args = tuple(list(a) if isinstance(a, list | tuple) else a for a in args)
            key = _question_key(method, args)
            if key not in self._memo and key not in todo:
                todo[key] = self._handle.ask.remote(method, *args)
        for key, hit in zip(todo, ray.get(list(todo.values())), strict=True):
            if hit[0] == "ok" or hit[2] == Status.LLM_UNPARSED.value:
                self._memo[key] = hit

    def choose_objects(self, task: str, objects: list[str]) -> ObjectChoice:
        return self._call("choose_objects", task, list(objects))

    def choose_part(self, task: str, object_name: str) -> PartChoice:
        return self._call("choose_part", task, object_name)

    def alternatives(self, task: str, object_name: str, tried: list[str]) -> PartChoice:
        return self._call("alternatives", task, object_name, list(tried))

    def info(self) -> dict[str, Any]:
        return dict(self._info)

    def usage(self) -> dict[str, int]:
        """The run's counters (from the actor: one grounder for all workers)."""
        return ray.get(self._handle.usage.remote())
