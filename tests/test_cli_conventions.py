"""CLI conventions (issue 13 item 6), checked over the whole command tree: every `--help` has an example and no
`<bool>` beside a flag; `oval --version`; usage errors are one `error: ...` line on stderr with exit 2; the
long commands take `--no-progress`, and their bars go to stderr only."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tomllib
from importlib.metadata import PackageNotFoundError
from pathlib import Path

import numpy as np
import pytest
import typer.main
from test_score_cli import KNIFE, MUG, umd_label, write_umd
from typer.testing import CliRunner

import tools.cli
from tools.cli import app

ROOT = Path(__file__).resolve().parents[1]
runner = CliRunner()


def _tree(cmd, path: tuple[str, ...] = ()):
    yield path, cmd
    for name, sub in sorted(getattr(cmd, "commands", {}).items()):
        yield from _tree(sub, (*path, name))


COMMANDS = dict(_tree(typer.main.get_command(app)))
PATHS = list(COMMANDS)
WITH_PROGRESS = [p for p in PATHS if p[:1] in {("score",), ("export",), ("synth",)} and len(p) == 2]
WITH_PROGRESS += [("label",), ("audit",)]


def test_the_tree_is_walked():
    names = {" ".join(p) for p in PATHS}
    expected = {
        "", "audit", "label", "presets", "cache stats", "cache export", "cache import", "cache clear", "cache table",
        "export coco", "export masks", "export yolo-seg", "export cornell", "export jacquard", "export graspnet",
        "export contact-graspnet", "export label-studio", "import label-studio", "import coco", "import decisions",
        "manifest umd", "manifest agd20k", "manifest folder", "score umd", "score agd20k", "synth umd",
    }
    assert expected <= names, expected - names
    assert len(WITH_PROGRESS) >= 13


@pytest.mark.parametrize("path", PATHS, ids=[" ".join(p) or "oval" for p in PATHS])
def test_help_has_an_example_and_plain_flags(path):
    res = runner.invoke(app, [*path, "--help"])
    assert res.exit_code == 0, res.output
    assert "Example" in res.stdout, f"`oval {' '.join(path)} --help` has no example"
    assert "<bool>" not in res.stdout
    flags = [p for p in COMMANDS[path].params if getattr(p, "is_flag", False)]
    for flag in flags:  # every flag is listed, with no value type beside it
        assert flag.opts[0] in res.stdout


def test_top_level_help_lists_the_workflow():
    out = runner.invoke(app, ["--help"]).stdout
    steps = [line for line in out.splitlines() if line.strip()[:3] in {"1. ", "2. ", "3. "}]
    assert len(steps) == 3, out
    assert "manifest" in steps[0] and "synth" in steps[0]
    assert "oval label" in steps[1]
    assert all(word in steps[2] for word in ("audit", "score", "export"))


def _pyproject_version() -> str:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]


def test_version():
    res = runner.invoke(app, ["--version"])
    assert res.exit_code == 0
    assert res.stdout == f"oval-prompt {tools.cli.package_version()}\n"
    assert tools.cli.package_version().count(".") >= 1


def test_version_without_an_installed_distribution(monkeypatch):
    def not_installed(name):
        raise PackageNotFoundError(name)

    monkeypatch.setattr(tools.cli, "version", not_installed)
    res = runner.invoke(app, ["--version"])
    assert res.exit_code == 0 and res.stdout == f"oval-prompt {_pyproject_version()}\n"


ERRORS = [
    (["label", "m.parquet"], "missing option"),  # click's own usage errors
    (["bogus"], "no such command"),
    (["audit", "run", "-o", "rep", "--sample", "-1"], "--sample"),
    (["label", "m.parquet", "-o", "out", "--nope"], "no such option"),
    (["synth", "umd", "{tmp}/s", "--categories", "spork"], "spork"),  # BadParameter from a command
    (["audit", "{tmp}/none", "-o", "{tmp}/rep"], "run directory not found"),  # was `oval audit: ...`
    (["export", "coco", "{tmp}/none", "-o", "{tmp}/c.json"], "not found"),
    (["export", "graspnet", "{tmp}/none", "-o", "{tmp}/g"], "not found"),
    (["score", "umd", "{tmp}/none", "--protocol", "nope"], "full, myers"),
    (["cache", "stats", "-s", "{tmp}/none"], "no prompt store"),
    (["manifest", "umd", "{tmp}/none", "-o", "{tmp}/m.parquet"], "not found"),
    (["import", "decisions", "{tmp}/d.jsonl", "--run", "{tmp}/none", "-o", "{tmp}/r"], "not found"),
    (["presets", "no-such-preset"], "no-such-preset"),
]


@pytest.mark.parametrize(("args", "says"), ERRORS, ids=[" ".join(a[:2]) + f"-{i}" for i, (a, _) in enumerate(ERRORS)])
def test_a_usage_error_is_one_error_line_and_exit_2(tmp_path, args, says):
    res = runner.invoke(app, [a.replace("{tmp}", str(tmp_path)) for a in args])
    assert res.exit_code == 2, res.output
    assert res.stdout == ""
    assert res.stderr.startswith("error: ") and len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert says in res.stderr.lower()


def test_the_installed_entry_point_exits_2_with_one_line(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    res = subprocess.run([sys.executable, "-m", "tools.cli", "label", str(tmp_path / "m.parquet")],
                         capture_output=True, text=True, env=env, cwd=tmp_path, timeout=120)
    assert res.returncode == 2 and res.stdout == ""
    assert res.stderr.startswith("error: missing option") and res.stderr.count("\n") == 1, res.stderr


@pytest.mark.parametrize("path", WITH_PROGRESS, ids=[" ".join(p) for p in WITH_PROGRESS])
def test_long_commands_take_no_progress(path):
    opts = {o for p in COMMANDS[path].params for o in [*p.opts, *getattr(p, "secondary_opts", [])]}
    assert {"--progress", "--no-progress"} <= opts


def _run(tmp_path: Path) -> Path:
    labels = {KNIFE: umd_label(0), MUG: umd_label(1)}
    masks = {(KNIFE, "grasp"): labels[KNIFE] == 1, (KNIFE, "cut"): labels[KNIFE] == 2, (MUG, "grasp"): None}
    return write_umd(tmp_path / "umd", masks, labels, tmp_path / "out")


def test_score_bar_is_on_stderr_and_off_with_no_progress(tmp_path):
    out = _run(tmp_path)
    res = runner.invoke(app, ["score", "umd", str(out), "-f", "json", "-j", "1"])
    assert res.exit_code == 0, res.output
    assert "score umd" in res.stderr and "2/2" in res.stderr
    assert json.loads(res.stdout)["counts"]["scored"] >= 1  # stdout is the report alone
    quiet = runner.invoke(app, ["score", "umd", str(out), "-f", "json", "-j", "1", "--no-progress"])
    assert quiet.exit_code == 0 and quiet.stderr == "" and json.loads(quiet.stdout) == json.loads(res.stdout)


@pytest.mark.parametrize("fmt", ["masks", "graspnet"])
def test_export_bar_is_on_stderr_and_off_with_no_progress(tmp_path, fmt):
    out = _run(tmp_path)
    res = runner.invoke(app, ["export", fmt, str(out), "-o", str(tmp_path / "a")])
    assert res.exit_code == 0, res.output
    assert f"export {fmt}" in res.stderr and "wrote" in res.stdout and "/s]" not in res.stdout
    quiet = runner.invoke(app, ["export", fmt, str(out), "-o", str(tmp_path / "b"), "--no-progress"])
    assert quiet.exit_code == 0 and quiet.stderr == "", quiet.stderr


def test_synth_bar_replaces_the_two_second_lines(tmp_path):
    args = ["synth", "umd", "--scenes", "2", "--categories", "knife"]
    res = runner.invoke(app, [*args[:2], str(tmp_path / "a"), *args[2:]])
    assert res.exit_code == 0, res.output
    assert "synth umd" in res.stderr and "2/2" in res.stderr and "s/frame" not in res.stderr
    quiet = runner.invoke(app, [*args[:2], str(tmp_path / "b"), *args[2:], "--no-progress"])
    assert quiet.exit_code == 0 and quiet.stderr == "" and "2 frames" in quiet.stdout
    assert np.array_equal(*(np.fromfile(tmp_path / d / "category_split.txt", np.uint8) for d in "ab"))
