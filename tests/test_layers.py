"""The floors of the house (docs/architecture.md): which package may import which. Read from the source
with `ast`, every import counted, also those inside functions."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("schemas", "storage", "manifests", "cache", "stages", "pipeline", "tools")
RUN_READERS = {"schemas", "storage", "cache", "manifests", "tools/errors", "tools/progress"}

# A unit is a top-level package, or a sub-package / module of tools/.
ALLOWED: dict[str, set[str]] = {
    "schemas": set(),
    "storage": {"schemas"},
    "manifests": {"schemas", "storage"},
    "cache": {"schemas", "storage"},
    "stages": {"schemas", "storage", "cache"},
    "pipeline": {"schemas", "storage", "manifests", "cache", "stages", "ray"},
    # Reading a finished run needs neither stage nor pipeline code.
    "tools/score": RUN_READERS,
    "tools/audit": RUN_READERS,
    "tools/export": RUN_READERS,
    "tools/review": RUN_READERS | {"tools/export", "tools/regrasp"},
    "tools/regrasp": {"schemas", "stages", "storage"},  # grasps for corrected masks: the grasp stage's code
    "tools/synth": RUN_READERS,
    "tools/errors": {"storage", "manifests"},
    "tools/progress": set(),
    "tools/manifest_cli": {"manifests", "tools/errors", "tools/progress"},
    "tools/label_cli": {"pipeline", "storage", "tools/errors", "tools/progress"},
    "tools/presets_cli": {"pipeline", "tools/errors", "tools/progress"},
}
FREE = {"tools/cli", "tools/bench", "tools/__init__"}  # the command tree and the benchmarks may use every floor but Ray


def _unit(parts: tuple[str, ...]) -> str:
    if parts[0] != "tools" or len(parts) == 1:
        return parts[0]
    return f"tools/{parts[1].removesuffix('.py')}"


def _imports(path: Path) -> set[str]:
    out = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        names = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module]
        for name in names:
            parts = tuple(name.split("."))
            if parts[0] in PACKAGES:
                out.add(_unit(parts))
            elif parts[0] == "ray":
                out.add("ray")
    return out


def _sources() -> list[Path]:
    return sorted(p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py"))


@pytest.mark.parametrize("path", _sources(), ids=lambda p: str(p.relative_to(ROOT)))
def test_each_module_imports_only_the_floors_below_it(path: Path) -> None:
    unit = _unit(path.relative_to(ROOT).parts)
    found = _imports(path) - {unit}
    if unit in FREE:
        assert "ray" not in found, f"{path.relative_to(ROOT)} imports ray: only pipeline/ does"
        return
    assert unit in ALLOWED, f"{unit} is a new floor: add it to ALLOWED here and to docs/architecture.md"
    bad = found - ALLOWED[unit]
    assert not bad, f"{path.relative_to(ROOT)} ({unit}) imports {sorted(bad)}; allowed: {sorted(ALLOWED[unit])}"
