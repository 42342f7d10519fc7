"""The README documents every manifest and record column the schemas define."""

from __future__ import annotations

from pathlib import Path

from schemas.manifest import MANIFEST_SCHEMA
from schemas.record import GRASP_STRUCT, RECORD_SCHEMA

README = (Path(__file__).resolve().parents[1] / "README.md").read_text()


def test_every_column_is_documented():
    missing = [n for n in [*MANIFEST_SCHEMA.names, *RECORD_SCHEMA.names] if f"`{n}`" not in README]
    assert not missing, f"README lacks columns {missing}"


def test_every_grasp_field_is_documented():
    missing = [f.name for f in GRASP_STRUCT if f"`{f.name}`" not in README]
    assert not missing, f"README lacks grasp fields {missing}"


def test_quick_start_commands_exist_in_the_makefile():
    makefile = (Path(__file__).resolve().parents[1] / "Makefile").read_text()
    assert "make demo" in README and "make test" in README
    assert "\ndemo:" in makefile and "\ntest:" in makefile
