"""`oval cache stats | export | import | clear | table`, and the table round trip: replaying the exported
table (`table:FILE.toml`, no LLM) gives the same objects and parts as the LLM run."""

from __future__ import annotations

import json
import tomllib

import pytest
from llm_server import LLMServer, NameSegmenter, PaperBrain, stage_rows
from typer.testing import CliRunner

from stages.ground.base import GROUNDERS
from stages.ground.stage import GroundStage
from stages.segment.stage import SegmentStage
from tools.cli import app

TABLE = {
    ("cup", "contain"): ["top", "rim", "inner body"],
    ("cup", "wrap-grasp"): ["side", "body"],
    ("knife", "cut"): ["blade", "edge"],
    ("knife", "grasp"): ["handle"],
    ("mug", "grasp"): ["handle"],
    ("mug", "contain"): ["inside"],
    ("spoon", "scoop"): ["head", "bowl"],
}
KNOWN = {("cup", "inner body"), ("cup", "body"), ("knife", "blade"), ("knife", "handle"), ("mug", "handle"),
         ("spoon", "bowl")}
CASES = [
    (["cup"], "contain"), (["cup"], "wrap-grasp"), (["knife"], "cut"), (["knife"], "grasp"),
    (["mug"], "grasp"), (["spoon"], "scoop"), (["spoon"], "cut"), (["cup"], "cut"), (["mug"], "contain"),
]
runner = CliRunner()


def label(grounder, tmp_path, cases=CASES):
    rows = stage_rows(tmp_path, cases)
    for stage in (GroundStage(grounder), SegmentStage(NameSegmenter(KNOWN), grounder, "full", 3)):
        stage.setup()
        rows = stage(rows)
    return rows


def outcome(rows):
    return [(r["object_label"], r["part"], r["parts_tried"], r["status"]) for r in rows]


@pytest.fixture
def llm_run(tmp_path):
    with LLMServer(PaperBrain(TABLE)) as srv:
        g = GROUNDERS.create("openai:test-model", base_url=srv.base_url, store=str(tmp_path / "OUT" / "prompt-store"))
        rows = label(g, tmp_path)
        g.close()
        yield tmp_path / "OUT", rows, srv


def test_table_round_trip_replays_the_llm_run_without_an_llm(llm_run, tmp_path):
    out, rows, srv = llm_run
    res = runner.invoke(app, ["cache", "table", "-o", str(tmp_path / "grounding.toml"), "--store", str(out)])
    assert res.exit_code == 0, res.output
    doc = tomllib.loads((tmp_path / "grounding.toml").read_text())
    entries = {(e["object"], e["task"]): e for e in doc["entry"]}
    assert entries[("cup", "contain")]["parts"] == ["top", "rim", "inner body"]
    assert entries[("cup", "contain")]["can_do"] is True
    assert entries[("spoon", "cut")]["can_do"] is False
    n = len(srv.requests)
    replay = GROUNDERS.create(f"table:{tmp_path / 'grounding.toml'}")
    assert replay.source.startswith("table:") and "prompt store" in replay.source
    again = label(replay, tmp_path)
    assert outcome(again) == outcome(rows)
    assert len(srv.requests) == n
    statuses = {r["status"] for r in rows}
    assert statuses == {"pending", "no_object", "no_part"}  # every kind of outcome is covered


def test_stats_export_import_clear(llm_run, tmp_path):
    out, rows, srv = llm_run
    res = runner.invoke(app, ["cache", "stats", "--store", str(out / "prompt-store"), "--json"])
    assert res.exit_code == 0, res.output
    st = json.loads(res.output)
    assert st["entries"] == len(srv.requests) and st["models"] == {"test-model": st["entries"]}
    assert st["by_kind"]["objects"] == len(CASES)
    res = runner.invoke(app, ["cache", "stats", "-s", str(out)])
    assert f"entries: {st['entries']}" in res.output
    dump = tmp_path / "store.jsonl"
    res = runner.invoke(app, ["cache", "export", str(dump), "-s", str(out)])
    assert res.exit_code == 0 and len(dump.read_text().splitlines()) == st["entries"]
    res = runner.invoke(app, ["cache", "import", str(dump), "-s", str(tmp_path / "other")])
    assert res.exit_code == 0 and f"imported {st['entries']} entries" in res.output
    res = runner.invoke(app, ["cache", "clear", "-s", str(out), "--yes"])
    assert res.exit_code == 0 and f"cleared {st['entries']}" in res.output
    res = runner.invoke(app, ["cache", "stats", "-s", str(out), "--json"])
    assert json.loads(res.output)["entries"] == 0


def test_import_of_a_bad_file_names_the_line_and_exits_2(tmp_path):
    bad = tmp_path / "bad.jsonl"
    bad.write_text('{"key": "x"}\n')
    res = runner.invoke(app, ["cache", "import", str(bad), "-s", str(tmp_path / "s")])
    assert res.exit_code == 2 and "bad.jsonl:1" in res.output


def test_a_missing_store_is_a_usage_error(tmp_path):
    res = runner.invoke(app, ["cache", "stats", "-s", str(tmp_path / "nope")])
    assert res.exit_code == 2 and "no prompt store" in res.output
