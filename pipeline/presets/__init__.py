"""Run presets shipped with the package: `oval label --preset NAME` (listed by `oval presets`).

A preset is a run.toml (sections [detector], [segmenter], [grounding], [grasp], [run]) plus a [preset]
table with a one-line `description` and the `checkpoints` it downloads or needs. The config loader
applies a preset first; a run.toml and command-line flags override it.
"""

from __future__ import annotations

import tomllib
from importlib import resources
from typing import Any

from pipeline.config import ConfigError

_META = "preset"


def _files() -> dict[str, Any]:
    root = resources.files(__package__)
    return {p.name[: -len(".toml")]: p for p in root.iterdir() if p.name.endswith(".toml")}


def _read(name: str) -> dict[str, Any]:
    files = _files()
    if name not in files:
        raise ConfigError(f"unknown preset {name!r}; shipped presets: {', '.join(sorted(files))}")
    try:
        data = tomllib.loads(files[name].read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"preset {name}: {exc}") from exc
    meta = data.get(_META)
    if not isinstance(meta, dict) or not isinstance(meta.get("description"), str):
        raise ConfigError(f"preset {name}: needs a [preset] table with a description")
    return data


def preset_text(name: str) -> str:
    """The preset as a run.toml: the shipped TOML with its [preset] table commented out."""
    _read(name)
    out, in_meta = [], False
    for line in _files()[name].read_text(encoding="utf-8").splitlines():
        stripped = line.strip()
        if stripped.startswith("[") and not stripped.startswith("[["):
            in_meta = stripped == f"[{_META}]"
        out.append(f"# {line}" if in_meta and stripped and not stripped.startswith("#") else line)
    return "\n".join(out) + "\n"


def load_preset(name: str) -> dict[str, dict[str, Any]]:
    """The preset's config sections (without its [preset] table), for pipeline.config.load_config(base=)."""
    data = _read(name)
    return {k: v for k, v in data.items() if k != _META}


def list_presets() -> list[tuple[str, str, list[str]]]:
    """(name, description, checkpoints) for every shipped preset, sorted by name."""
    out = []
    for name in sorted(_files()):
        meta = _read(name)[_META]
        out.append((name, meta["description"], [str(c) for c in meta.get("checkpoints", [])]))
    return out
