"""The user-level prompt store shared by runs: where it is, `store = "out" | "none"`, two runs at once on
one store, and a second run over the same corpus into a new OUT that sends no request."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import pytest
from llm_server import LLMServer, PaperBrain
from test_llm_pipeline import write_corpus

from cache.store import PromptStore, default_store_dir
from pipeline.build import run_context
from pipeline.config import load_config
from stages.context import RunContext
from stages.ground.base import GROUNDERS
from stages.ground.openai import store_dir
from storage.errors import SpecError
from tests.helpers.umd_data import OVAL, ROOT

TABLE = {("knife", "cut"): ["blade"], ("mug", "contain"): ["inner body"], ("spoon", "scoop"): ["bowl"]}
OBJECTS = ["knife", "mug", "spoon"]
TASKS = ["cut", "contain", "scoop"]
# object prompts (one per task: each item shows one object) + part prompts of the capable objects
DISTINCT = len(OBJECTS) * len(TASKS) + len(TABLE)
ARGS = ["--detector", "gt", "--segmenter", "gt", "--grounding", "openai:test-model", "--grasp", "none",
        "--workers", "1", "--no-progress"]


def test_the_default_store_follows_the_environment(tmp_path):
    assert default_store_dir({"OVAL_PROMPT_STORE": str(tmp_path / "s"), "XDG_CACHE_HOME": "/x"}) == tmp_path / "s"
    assert default_store_dir({"XDG_CACHE_HOME": str(tmp_path)}) == tmp_path / "oval-prompt" / "prompt-store"
    assert default_store_dir({}) == Path.home() / ".cache" / "oval-prompt" / "prompt-store"


def test_tests_never_use_the_real_user_cache(own_prompt_store):
    assert default_store_dir() == own_prompt_store
    assert not str(default_store_dir()).startswith(str(Path.home() / ".cache"))


def test_store_option_out_none_unset_and_a_directory(tmp_path):
    out = tmp_path / "OUT"
    ctx = run_context(load_config(None, {}), out)
    assert store_dir(None, ctx) == default_store_dir()  # unset: the user-level store
    assert store_dir("out", ctx) == out / "prompt-store"
    assert store_dir("none", ctx) is None
    assert store_dir(str(tmp_path / "d"), ctx) == tmp_path / "d"
    with pytest.raises(SpecError, match='store = "out" needs a run folder'):
        store_dir("out", RunContext())
    # a run folder that already holds its own store (store = "out", an older run) keeps it on --resume
    (out / "prompt-store").mkdir(parents=True)
    assert store_dir(None, run_context(load_config(None, {}), out)) == out / "prompt-store"


def test_store_out_is_a_per_run_store(tmp_path):
    with LLMServer(PaperBrain(TABLE)) as srv:
        g = GROUNDERS.create("openai:test-model", base_url=srv.base_url, store="out",
                             context=RunContext(prompt_store=tmp_path / "OUT" / "prompt-store"))
        g.choose_part("cut", "knife")
        g.close()
    assert len(PromptStore(tmp_path / "OUT" / "prompt-store")) == 1
    assert not default_store_dir().exists()


def _start(manifest: Path, out: Path, env: dict[str, str]) -> subprocess.Popen:
    return subprocess.Popen([*OVAL, "label", str(manifest), "-o", str(out), *ARGS], cwd=ROOT,
                            env={**os.environ, **env}, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def test_two_runs_at_once_share_one_store_and_a_third_sends_nothing(tmp_path):
    manifest = write_corpus(tmp_path / "data", 12, OBJECTS, TASKS)
    store = tmp_path / "shared-store"
    with LLMServer(PaperBrain(TABLE, slow_s=0.05)) as srv:
        env = {"OVAL_PROMPT_STORE": str(store), "OPENAI_BASE_URL": srv.base_url}
        runs = [_start(manifest, tmp_path / f"out{i}", env) for i in (1, 2)]
        for proc in runs:
            output, _ = proc.communicate(timeout=600)
            assert proc.returncode == 0, output
        both = len(srv.requests)
        assert DISTINCT <= both <= 2 * DISTINCT  # each run asks each distinct prompt at most once
        entries = list(PromptStore(store).entries())
        assert len(entries) == DISTINCT and len({e["key"] for e in entries}) == DISTINCT
        for i in (1, 2):
            run = json.loads((tmp_path / f"out{i}" / "run.json").read_text())
            assert run["grounding"]["store"] == str(store)  # run.json names the store used
            assert run["grounding_usage"]["requests"] <= DISTINCT
            assert not (tmp_path / f"out{i}" / "prompt-store").exists()
        third = _start(manifest, tmp_path / "out3", env)
        output, _ = third.communicate(timeout=600)
        assert third.returncode == 0, output
        assert len(srv.requests) == both  # a new OUT over the same corpus: zero requests
    run3 = json.loads((tmp_path / "out3" / "run.json").read_text())
    assert run3["grounding_usage"]["requests"] == 0 and run3["grounding_usage"]["store_hits"] == DISTINCT
    # `oval audit` finds the shared store from run.json and names it
    res = subprocess.run([*OVAL, "audit", str(tmp_path / "out3"), "-o", str(tmp_path / "rep"), "--no-progress"],
                         cwd=ROOT, env={**os.environ, **env}, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    html = (tmp_path / "rep" / "index.html").read_text()
    assert f"Prompts and answers from the prompt store <code>{store}</code>" in html
