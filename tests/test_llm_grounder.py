"""The `openai:MODEL` grounder against the loopback server: the paper's prompts, the store, follow-ups,
failure statuses, coalescing and the secret."""

from __future__ import annotations

import json
import pickle
import threading
from pathlib import Path

import pytest
from llm_server import LLMServer, PaperBrain, Reply, chat

from cache.store import PromptStore
from schemas.status import Status
from stages.context import RunContext
from stages.ground import prompts
from stages.ground.base import GROUNDERS, GroundingError
from storage.errors import SpecError

TABLE = {
    ("knife", "cut"): ["blade", "edge"],
    ("scissors", "cut"): ["blades"],
    ("mug", "contain"): ["inner body", "interior", "inside"],
    ("mug", "grasp"): ["handle"],
}
SECRET = "sk-test-0123456789abcdef-SECRET"


@pytest.fixture
def server():
    brain = PaperBrain(TABLE)
    with LLMServer(brain) as srv:
        srv.brain_obj = brain
        yield srv


def grounder(srv: LLMServer, store: Path | None, **kw):
    kw.setdefault("backoff_s", 0.01)
    return GROUNDERS.create("openai:test-model", base_url=srv.base_url,
                            store=str(store) if store else "none", **kw)


def test_request_bodies_are_the_papers_prompts_at_temperature_0(server, tmp_path):
    g = grounder(server, tmp_path / "store")
    objs = g.choose_objects("cut", ["spoon", "knife", "mug"])
    part = g.choose_part("cut", "knife")
    alt = g.alternatives("cut", "knife", ["blade"])
    assert objs.objects == ["knife"] and part.parts == ["blade"] and alt.parts == ["edge"]
    assert [r["model"] for r in server.requests] == ["test-model"] * 3
    assert all(r["temperature"] == 0.0 and "response_format" not in r for r in server.requests)
    assert [r["messages"] for r in server.requests] == [
        [{"role": "user", "content": prompts.object_prompt("cut", ["knife", "mug", "spoon"])}],
        [{"role": "user", "content": prompts.part_prompt("cut", "knife")}],
        [{"role": "user", "content": prompts.alternatives_prompt("cut", "knife", ["blade"])}],
    ]
    assert server.requests[0]["messages"][0]["content"] == (
        "Your task is to cut. Which of these objects can do this task: knife, mug, spoon\n"
        "Answer like the following:\n\nObjects:\nReason:"
    )
    assert objs.reason == "knife can cut." and len(objs.prompt_keys) == 1
    assert g.source == "openai:test-model"


def test_the_store_answers_a_rerun_with_zero_requests(server, tmp_path):
    g = grounder(server, tmp_path / "store")
    first = [g.choose_objects("contain", ["mug", "knife"]), g.choose_part("contain", "mug")]
    g.choose_objects("contain", ["knife", "mug"])  # the same question: memo, no request
    assert len(server.requests) == 2
    g2 = pickle.loads(pickle.dumps(grounder(server, tmp_path / "store")))
    again = [g2.choose_objects("contain", ["knife", "mug"]), g2.choose_part("contain", "mug")]
    assert len(server.requests) == 2
    assert [c.prompt_keys for c in again] == [c.prompt_keys for c in first]
    assert again[1].parts == ["inner body"]
    u = g2.usage()
    assert u["requests"] == 0 and u["store_hits"] == 2
    assert g.usage()["requests"] == 2 and g.usage()["prompt_tokens"] == 24 and g.usage()["memo_hits"] == 1


def test_sampling_params_are_sent_and_max_tokens_0_is_left_out(server, tmp_path):
    grounder(server, None, temperature=0.5, seed=7, max_tokens=64).choose_part("cut", "knife")
    grounder(server, None, max_tokens=0).choose_part("cut", "knife")
    first, second = server.requests
    assert (first["temperature"], first["seed"], first["max_tokens"]) == (0.5, 7, 64)
    assert "max_tokens" not in second and "seed" not in second and second["temperature"] == 0.0


def test_structured_output_sends_the_schema_and_reads_json(server, tmp_path):
    g = grounder(server, tmp_path / "s", structured_output=True)
    assert g.choose_part("grasp", "mug").parts == ["handle"]
    body = server.requests[0]
    assert body["response_format"] == prompts.response_format("part")
    # a structured question is another prompt: another key
    plain = grounder(server, tmp_path / "s").choose_part("grasp", "mug")
    assert len(server.requests) == 2 and plain.parts == ["handle"]


def test_truncated_json_gets_one_follow_up_and_the_good_answer_is_stored(server, tmp_path):
    server.push(chat('{"part": "bla', finish_reason="length"))
    g = grounder(server, tmp_path / "s", structured_output=True)
    choice = g.choose_part("cut", "knife")
    assert choice.parts == ["blade"]
    follow = server.requests[1]["messages"]
    assert follow[0] == server.requests[0]["messages"][0]
    assert follow[1] == {"role": "assistant", "content": '{"part": "bla'}
    assert follow[2]["role"] == "user" and "could not read" in follow[2]["content"]
    entry = PromptStore(tmp_path / "s").get(choice.prompt_keys[0])
    assert entry["followup"] is True and entry["parsed"]["names"] == ["blade"]
    assert g.usage()["followups"] == 1
    grounder(server, tmp_path / "s", structured_output=True).choose_part("cut", "knife")
    assert len(server.requests) == 2


def test_unparseable_after_the_follow_up_is_llm_unparsed_with_raw_and_never_stored(server, tmp_path):
    server.push(chat("I would say the knife, probably."), chat("Honestly, the knife."))
    g = grounder(server, tmp_path / "s")
    with pytest.raises(GroundingError) as info:
        g.choose_objects("cut", ["knife", "spoon"])
    assert info.value.status == Status.LLM_UNPARSED
    assert "I would say the knife" in info.value.raw and "Honestly, the knife." in info.value.raw
    assert len(PromptStore(tmp_path / "s")) == 0
    with pytest.raises(GroundingError):
        g.choose_objects("cut", ["spoon", "knife"])  # remembered for this run: no new request
    assert len(server.requests) == 2
    assert grounder(server, tmp_path / "s").choose_objects("cut", ["knife", "spoon"]).objects == ["knife"]


def test_server_failure_past_retries_is_llm_error_and_never_stored(server, tmp_path):
    server.brain = lambda body: Reply(status=500, body="internal error")
    g = grounder(server, tmp_path / "s", max_retries=2)
    with pytest.raises(GroundingError) as info:
        g.choose_part("cut", "knife")
    assert info.value.status == Status.LLM_ERROR and "3 attempts" in str(info.value)
    assert len(server.requests) == 3 and len(PromptStore(tmp_path / "s")) == 0


def test_each_fault_is_survived(server, tmp_path):
    server.push(Reply(status=429, headers={"retry-after-ms": "10"}, body={}), Reply(drop=True),
                Reply(body="{not json"), Reply(status=503, body=""), Reply(delay_s=0.6, body={}))
    g = grounder(server, tmp_path / "s", timeout_s=0.3, max_retries=5)
    assert g.choose_part("contain", "mug").parts == ["inner body"]
    assert len(server.requests) == 6 and g.usage()["retries"] == 5


def test_concurrent_identical_questions_send_one_request(tmp_path):
    with LLMServer(PaperBrain(TABLE, slow_s=0.2)) as srv:
        g = grounder(srv, tmp_path / "s")
        out = []
        threads = [threading.Thread(target=lambda: out.append(g.choose_part("cut", "knife"))) for _ in range(6)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert len(srv.requests) == 1 and [c.parts for c in out] == [["blade"]] * 6
        assert g.usage()["coalesced"] + g.usage()["memo_hits"] == 5


def test_options_are_checked():
    with pytest.raises(SpecError, match=r"\[grounding\] unknown key 'tempreature'"):
        GROUNDERS.create("openai:m", tempreature=0.0)
    with pytest.raises(SpecError, match="api_key_env"):
        GROUNDERS.create("openai:m", api_key="sk-x")
    with pytest.raises(SpecError, match="max_tokens"):
        GROUNDERS.create("openai:m", max_tokens="many")
    with pytest.raises(SpecError, match="model name"):
        GROUNDERS.create("openai:")


def test_env_defaults_and_the_secret_never_lands_on_disk(server, tmp_path, monkeypatch):
    monkeypatch.setenv("OPENAI_API_KEY", SECRET)
    monkeypatch.setenv("OPENAI_BASE_URL", server.base_url)
    out = tmp_path / "OUT"
    g = GROUNDERS.create("openai:test-model", context=RunContext(prompt_store=out / "prompt-store"))
    g.choose_objects("cut", ["knife", "scissors"])
    g.choose_part("cut", "scissors")
    server.push(Reply(status=401, body={"error": f"bad key {SECRET}"}))
    with pytest.raises(GroundingError) as info:
        g.choose_part("cut", "knife")
    assert SECRET not in str(info.value) and server.base_url not in str(info.value)
    assert server.headers[0]["Authorization"] == f"Bearer {SECRET}"
    (out / "info.json").write_text(json.dumps(g.info()))
    g.close()
    files = [p for p in out.rglob("*") if p.is_file()]
    assert any("prompt-store" in str(p) for p in files)
    for p in files:
        data = p.read_bytes()
        assert SECRET.encode() not in data, p
        assert server.base_url.encode() not in data, p


def test_openai_without_a_key_is_a_clear_error(monkeypatch):
    monkeypatch.delenv("OPENAI_API_KEY", raising=False)
    monkeypatch.delenv("OPENAI_BASE_URL", raising=False)
    g = GROUNDERS.create("openai:gpt-4o", store="none")
    with pytest.raises(SpecError, match=r"\$OPENAI_API_KEY is not set"):
        g.setup()


def test_prefetch_sends_distinct_questions_concurrently(tmp_path):
    # Each answer waits until all three distinct questions are in flight at once: sent one after another,
    # the first would wait in vain and the barrier would break (no wall-clock budget, so load cannot fail it).
    brain = PaperBrain(TABLE)
    together = threading.Barrier(3, timeout=60)

    def answer(body):
        together.wait()
        return brain(body)

    with LLMServer(answer) as srv:
        g = grounder(srv, tmp_path / "s")
        calls = [("choose_part", ("cut", "knife")), ("choose_part", ("grasp", "mug")),
                 ("choose_objects", ("cut", ["knife", "scissors"])), ("choose_part", ("cut", "knife"))]
        g.prefetch(calls)
        assert not together.broken
        assert len(srv.requests) == 3
        assert g.choose_part("grasp", "mug").parts == ["handle"] and len(srv.requests) == 3
