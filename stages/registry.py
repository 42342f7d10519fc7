"""A small registry per stage kind: a spec string `name[:argument]` picks and builds a backend."""

from __future__ import annotations

import importlib
import inspect
from collections.abc import Callable
from typing import Any, Generic, TypeVar

from storage.errors import SpecError

T = TypeVar("T")


def split_spec(spec: str) -> tuple[str, str]:
    """`owlv2:google/owlv2-base` -> ("owlv2", "google/owlv2-base"); `gt` -> ("gt", "")."""
    name, _, arg = spec.strip().partition(":")
    if not name:
        raise SpecError(f"empty backend spec {spec!r}")
    return name, arg


class Registry(Generic[T]):
    """Maps a backend name to a factory `(argument, **options) -> backend`.

    Backends register lazily by module path so that importing the registry never imports torch or
    transformers; the module is imported when a spec names it.
    """

    def __init__(self, kind: str):
        self.kind = kind
        self._factories: dict[str, Callable[..., T]] = {}
        self._lazy: dict[str, str] = {}

    def register(self, name: str) -> Callable[[Callable[..., T]], Callable[..., T]]:
        def deco(factory: Callable[..., T]) -> Callable[..., T]:
            self._factories[name] = factory
            return factory

        return deco

    def register_lazy(self, name: str, module: str) -> None:
        """`module` registers `name` when imported."""
        self._lazy[name] = module

    def names(self) -> list[str]:
        return sorted(set(self._factories) | set(self._lazy))

    def create(self, spec: str, context: Any = None, **options: Any) -> T:
        """Build the backend a spec names. A dotted name (`mypkg.my_backend:arg`) is a plugin: its module is
        imported and its `make(arg, **options)` is the factory, so third-party backends need no registration.

        `options` are the user's (a config section's keys). `context` (a stages.context.RunContext) is the
        run's; it reaches only a factory that declares a `context` parameter."""
        name, arg = split_spec(spec)
        if name not in self._factories and name in self._lazy:
            importlib.import_module(self._lazy[name])
        if name not in self._factories and "." in name:
            try:
                module = importlib.import_module(name)
            except ImportError as exc:
                raise SpecError(f"{self.kind} plugin module {name!r} cannot be imported: {exc}") from exc
            if not callable(getattr(module, "make", None)):
                raise SpecError(f"{self.kind} plugin module {name!r} has no make(arg, **options) factory")
            self._factories[name] = module.make
        if name not in self._factories:
            raise SpecError(f"unknown {self.kind} backend {name!r} in spec {spec!r}; known: {', '.join(self.names())}")
        factory = self._factories[name]
        if context is not None and takes_context(factory):
            return factory(arg, context=context, **options)
        return factory(arg, **options)


def takes_context(factory: Callable[..., Any]) -> bool:
    """Whether a factory declares a parameter named `context` (a `**options` catch-all does not count)."""
    try:
        params = inspect.signature(factory).parameters
    except (TypeError, ValueError):
        return False
    p = params.get("context")
    return p is not None and p.kind in (p.KEYWORD_ONLY, p.POSITIONAL_OR_KEYWORD)
