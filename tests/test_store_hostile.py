"""Hostile prompt stores (issue 12 item 1): a cache.db crafted by someone else never runs code.

diskcache unpickles rows stored in pickle mode (and pickled keys); a store copied from a colleague or a
downloaded run folder could hold one. Every reader refuses such a store, naming it, before anything in
it is unpickled: `oval cache stats/export/table/import/clear`, `oval audit OUT`, and the grounder. The
audit opens a store read-only and never creates one.
"""

from __future__ import annotations

import json
import pickle
import sqlite3
from pathlib import Path

import diskcache
import pytest
from llm_server import LLMServer, PaperBrain
from test_audit_records import write_run
from typer.testing import CliRunner

from cache.store import PromptStore, StoreError, StoreReader, UnsafeStoreError, request_key
from schemas.status import Status
from stages.ground import prompts
from stages.ground.base import GROUNDERS, GroundingError
from stages.ground.openai import OpenAIGrounder
from storage.errors import SpecError
from tools.audit import build_report
from tools.cli import app

runner = CliRunner()
KEY = "ab" * 32


class Payload:
    """Unpickling this calls open(path, "w"): the file appearing is the code having run."""

    def __init__(self, path: Path):
        self.path = str(path)

    def __reduce__(self):
        return (open, (self.path, "w"))


def plain_cache(store: Path) -> diskcache.Cache:
    """A diskcache with its default (pickling) Disk: what an attacker would write a store with."""
    return diskcache.Cache(str(store))


def pickle_value_store(store: Path, marker: Path, big: bool = False) -> Path:
    c = plain_cache(store)
    c.set(KEY, Payload(marker) if not big else [Payload(marker), "x" * 70_000])  # big: a .val file
    c.close()
    return store


def pickle_key_store(store: Path, marker: Path) -> Path:
    c = plain_cache(store)
    c.set(Payload(marker), "{}")
    c.close()
    return store


def test_the_payload_is_real(tmp_path):
    """The crafted row does run code when diskcache unpickles it (so the tests below mean something)."""
    marker = tmp_path / "ran"
    pickle.loads(pickle.dumps(Payload(marker)))
    assert marker.exists()
    marker.unlink()
    c = plain_cache(pickle_value_store(tmp_path / "s", marker))
    c.get(KEY)
    assert marker.exists()


CRAFTED = [
    pytest.param(pickle_value_store, id="pickled-value"),
    pytest.param(lambda s, m: pickle_value_store(s, m, big=True), id="pickled-value-file"),
    pytest.param(pickle_key_store, id="pickled-key"),
]


@pytest.mark.parametrize("craft", CRAFTED)
@pytest.mark.parametrize("command", ["stats", "export", "table", "import", "clear"])
def test_cache_commands_refuse_a_pickle_store_without_running_it(tmp_path, craft, command):
    marker = tmp_path / "ran"
    store = craft(tmp_path / "store", marker)
    good = tmp_path / "good.jsonl"
    good.write_text("")
    args = {
        "stats": ["stats"],
        "export": ["export", str(tmp_path / "dump.jsonl")],
        "table": ["table", "-o", str(tmp_path / "t.toml")],
        "import": ["import", str(good)],
        "clear": ["clear", "--yes"],
    }[command]
    res = runner.invoke(app, ["cache", *args, "-s", str(store)])
    assert res.exit_code == 2, res.output
    assert res.output.startswith("error: prompt store") and str(store) in res.output
    assert "not written by oval" in res.output
    assert not marker.exists()
    assert not (tmp_path / "dump.jsonl").exists() and not (tmp_path / "t.toml").exists()


@pytest.mark.parametrize("craft", CRAFTED)
def test_audit_refuses_a_pickle_store_in_the_run_folder(tmp_path, craft):
    out, _ = write_run(tmp_path)
    marker = tmp_path / "ran"
    craft(out / "prompt-store", marker)
    res = runner.invoke(app, ["audit", str(out), "-o", str(tmp_path / "rep"), "--no-progress"])
    assert res.exit_code == 2, res.output
    assert "prompt-store" in res.output and "not written by oval" in res.output
    assert not marker.exists()


@pytest.mark.parametrize("craft", CRAFTED)
def test_the_grounder_refuses_a_pickle_store_at_setup(tmp_path, craft):
    marker = tmp_path / "ran"
    store = craft(tmp_path / "store", marker)
    g = GROUNDERS.create("openai:m", base_url="http://127.0.0.1:9/v1", store=str(store))
    with pytest.raises(SpecError, match="not written by oval") as info:
        g.setup()
    assert str(store) in str(info.value)
    assert not marker.exists()


def test_a_pickle_row_written_while_the_grounder_runs_is_llm_error_not_code(tmp_path):
    marker = tmp_path / "ran"
    with LLMServer(PaperBrain({("knife", "cut"): ["blade"]})) as srv:
        g = GROUNDERS.create("openai:m", base_url=srv.base_url, store=str(tmp_path / "store"))
        g.setup()  # a clean store: opened
        probe: OpenAIGrounder = GROUNDERS.create("openai:m", base_url=srv.base_url, store="none").backend
        request = probe._request("part", prompts.part_prompt("cut", "knife"))
        c = plain_cache(tmp_path / "store")
        c.set(request_key(request), Payload(marker))  # planted after setup
        c.close()
        with pytest.raises(GroundingError) as info:
            g.choose_part("cut", "knife")
        assert info.value.status == Status.LLM_ERROR and "not written by oval" in str(info.value)
        assert not marker.exists() and srv.requests == []
        g.close()


def test_a_row_naming_a_file_outside_the_store_is_refused_and_never_deleted(tmp_path):
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    store = tmp_path / "store"
    PromptStore(store).close()
    con = sqlite3.connect(store / "cache.db")
    con.execute("INSERT INTO Cache (key, raw, store_time, access_time, mode, filename, size) "
                "VALUES (?, 1, 0, 0, 3, ?, 8)", (KEY, str(victim)))
    con.commit()
    con.close()
    with pytest.raises(UnsafeStoreError, match="outside the store"):
        StoreReader(store)
    res = runner.invoke(app, ["cache", "clear", "--yes", "-s", str(store)])
    assert res.exit_code == 2 and victim.read_text() == "precious"


def test_an_unknown_setting_is_refused(tmp_path):
    store = tmp_path / "store"
    PromptStore(store).close()
    con = sqlite3.connect(store / "cache.db")
    con.execute("INSERT INTO Settings VALUES ('sqlite_query_only', 1)")
    con.commit()
    con.close()
    with pytest.raises(UnsafeStoreError, match="unknown setting 'sqlite_query_only'"):
        PromptStore(store)


def test_the_store_writes_and_reads_only_text(tmp_path):
    s = PromptStore(tmp_path / "s")
    with pytest.raises(StoreError, match="text or bytes"):
        s._cache.set(KEY, {"a": 1})  # would be pickled by a plain diskcache
    with pytest.raises(StoreError, match="keys are text"):
        s._cache.set(("a", 1), "{}")
    s.close()


def test_audit_opens_the_store_read_only_and_never_creates_one(tmp_path):
    out, _ = write_run(tmp_path, store=True)
    store = out / "prompt-store"
    before = {p.name: p.stat().st_mtime_ns for p in store.iterdir()}
    build_report(out, tmp_path / "rep", sample=None, progress=False)
    assert {p.name: p.stat().st_mtime_ns for p in store.iterdir()} == before  # no -wal/-shm, nothing touched
    # run.json points the store at a folder that holds none: nothing is created there.
    out2, _ = write_run(tmp_path / "b")
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    run = json.loads((out2 / "run.json").read_text())
    run.setdefault("config", {}).setdefault("grounding", {})["options"] = {"store": str(elsewhere)}
    (out2 / "run.json").write_text(json.dumps(run))
    html = build_report(out2, tmp_path / "rep2", sample=None, progress=False).read_text()
    assert "No prompt store found" in html
    assert list(elsewhere.iterdir()) == []
    with pytest.raises(ValueError, match="prompt store not found"):
        build_report(out2, tmp_path / "rep3", store=elsewhere, progress=False)
    assert list(elsewhere.iterdir()) == []


def test_cache_stats_and_export_do_not_write_the_store(tmp_path):
    out, _ = write_run(tmp_path, store=True)
    store = out / "prompt-store"
    before = {p.name: p.stat().st_mtime_ns for p in store.iterdir()}
    for args in (["stats"], ["export", str(tmp_path / "d.jsonl")], ["table", "-o", str(tmp_path / "t.toml")]):
        res = runner.invoke(app, ["cache", *args, "-s", str(store)])
        assert res.exit_code == 0, res.output
    assert {p.name: p.stat().st_mtime_ns for p in store.iterdir()} == before
    assert len((tmp_path / "d.jsonl").read_text().splitlines()) == 4


def test_label_resume_refuses_a_pickle_store_in_the_grounder_actor(ray_local, tmp_path):
    """`oval label --resume` on a run folder whose prompt-store was replaced: exit 2 naming the store; the
    grounder actor (which holds the API key) never unpickles it."""
    from test_llm_pipeline import write_corpus

    marker = tmp_path / "ran"
    manifest = write_corpus(tmp_path / "data", 2, ["knife"], ["cut"])
    out = tmp_path / "out"
    out.mkdir()
    pickle_value_store(out / "prompt-store", marker)
    with LLMServer(PaperBrain({("knife", "cut"): ["blade"]})) as srv:
        res = runner.invoke(app, ["label", str(manifest), "-o", str(out), "--resume", "--detector", "gt",
                                  "--segmenter", "gt", "--grounding", "openai:m", "--grasp", "none",
                                  "--workers", "1", "--no-progress"],
                            env={"OPENAI_BASE_URL": srv.base_url})
        assert srv.requests == []
    assert res.exit_code == 2, res.output
    assert "not written by oval" in res.output and "prompt-store" in res.output
    assert "Traceback" not in res.output
    assert not marker.exists()
