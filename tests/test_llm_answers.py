"""Hostile LLM answers (issue 12 item 3): the response body is capped (and read incrementally), llm_raw in
records is capped at 8 KiB and marked, and an answer echoing the API key is scrubbed before it is parsed,
stored, recorded or reported. Against the loopback server."""

from __future__ import annotations

import pytest
from llm_server import LLMServer, PaperBrain, Reply, chat, stage_rows, streamed_chat

from cache.store import PromptStore
from schemas.status import Status
from stages.ground.base import GROUNDERS, MAX_RAW_BYTES, GroundingError
from stages.ground.llm_client import ChatClient, LLMError
from stages.ground.stage import GroundStage

SECRET = "sk-answers-test-SECRET-55aa"
BODY = {"model": "m", "messages": [{"role": "user", "content": "hi"}]}


@pytest.fixture
def server():
    with LLMServer(PaperBrain({("knife", "cut"): ["blade"]})) as srv:
        yield srv


def grounder(srv: LLMServer, store, **kw):
    kw.setdefault("backoff_s", 0.01)
    return GROUNDERS.create("openai:test-model", base_url=srv.base_url, store=str(store), **kw)


def test_a_body_over_the_cap_is_an_error_and_not_retried(server):
    c = ChatClient(server.base_url, None, max_response_bytes=4096, backoff_s=0.0)
    server.push(chat("x" * 5000))  # with a Content-Length
    with pytest.raises(LLMError, match="over max_response_bytes = 4096"):
        c.complete(BODY)
    assert len(server.requests) == 1
    server.push(streamed_chat(5000))  # chunked: no length to check up front
    with pytest.raises(LLMError, match="over max_response_bytes = 4096"):
        c.complete(BODY)
    assert len(server.requests) == 2
    server.push(chat("Objects: knife\nReason: ok"))
    assert c.complete(BODY).text == "Objects: knife\nReason: ok"  # a small answer still passes


def test_a_huge_streamed_body_is_never_read_whole(server):
    c = ChatClient(server.base_url, None, backoff_s=0.0)  # the default cap: 256 KiB
    server.push(streamed_chat(256 * 1024 * 1024))
    with pytest.raises(LLMError, match=f"over max_response_bytes = {256 * 1024}"):
        c.complete(BODY)
    assert server.streamed < 32 * 1024 * 1024  # the client hung up long before the 256 MiB were sent


def test_a_slow_drip_past_the_timeout_is_a_timeout(server):
    c = ChatClient(server.base_url, None, timeout_s=0.5, max_retries=0, backoff_s=0.0)
    server.push(streamed_chat(40, piece=1, pause_s=0.05))  # each piece well within the read timeout
    with pytest.raises(LLMError, match="timeout"):
        c.complete(BODY)


def test_over_the_cap_is_llm_error_and_nothing_is_stored(server, tmp_path):
    g = grounder(server, tmp_path / "s", max_response_bytes=2048)
    server.push(chat("Part: blade\nReason: " + "long " * 1000))
    with pytest.raises(GroundingError) as info:
        g.choose_part("cut", "knife")
    assert info.value.status == Status.LLM_ERROR and "max_response_bytes" in str(info.value)
    assert len(PromptStore(tmp_path / "s")) == 0


def test_an_answer_over_64_kib_is_llm_error_and_not_stored(server, tmp_path):
    g = grounder(server, tmp_path / "s")
    server.push(chat("Part: blade\nReason: " + "r" * (100 * 1024)))
    with pytest.raises(GroundingError) as info:
        g.choose_part("cut", "knife")
    assert info.value.status == Status.LLM_ERROR and "64 KiB" in str(info.value)
    assert len(PromptStore(tmp_path / "s")) == 0


def test_a_long_reason_is_cut_to_4_kib_and_stored(server, tmp_path):
    g = grounder(server, tmp_path / "s")
    server.push(chat("Part: blade\nReason: " + "r" * 10_000))
    choice = g.choose_part("cut", "knife")
    assert choice.parts == ["blade"] and len(choice.reason.encode()) <= 4096 and choice.reason.endswith("...")
    assert len(PromptStore(tmp_path / "s")) == 1


def test_llm_raw_in_records_is_capped_and_marked(server, tmp_path):
    g = grounder(server, tmp_path / "s")
    junk = "I cannot say. " * 4000  # 56 KB, unparseable
    server.push(chat(junk), chat(junk))
    rows = stage_rows(tmp_path, [(["knife", "spoon"], "cut")])
    stage = GroundStage(g)
    stage.setup()
    rows = stage(rows)
    raw = rows[0]["llm_raw"]
    assert rows[0]["status"] == "llm_unparsed"
    assert len(raw.encode()) <= MAX_RAW_BYTES and raw.startswith("I cannot say.")
    assert raw.endswith(f"[... truncated: {2 * len(junk) + len(chr(10) + '--- after the follow-up ---' + chr(10))} "
                        "bytes in all]")
    assert len(rows[0]["error"]) <= 1000 and "\n" not in rows[0]["error"]


def test_an_answer_echoing_the_key_is_scrubbed_everywhere(server, tmp_path, monkeypatch):
    monkeypatch.setenv("OPENAI_API_KEY", SECRET)
    out = tmp_path / "OUT"
    g = GROUNDERS.create("openai:test-model", base_url=server.base_url, store=str(out / "prompt-store"),
                         backoff_s=0.01)
    server.push(chat(f"Part: blade\nReason: you sent {SECRET} from {server.base_url}"))
    choice = g.choose_part("cut", "knife")
    assert SECRET not in choice.reason and server.base_url not in choice.reason and "***" in choice.reason
    # An unparsed echo: neither the record's llm_raw nor its error holds the key.
    server.push(chat(f"My key is {SECRET}, objects {SECRET!r}"), chat(f"Still {SECRET}"))
    rows = GroundStage(g)(stage_rows(tmp_path, [(["knife", "spoon"], "cut")]))
    assert rows[0]["status"] == "llm_unparsed"
    assert SECRET not in rows[0]["llm_raw"] and SECRET not in rows[0]["error"] and "***" in rows[0]["llm_raw"]
    # A key inside the part name itself: scrubbed before parsing, so not in the parsed names either.
    server.push(chat(f"Part: {SECRET}\nReason: r"))
    parts = g.choose_part("grasp", "knife").parts
    assert SECRET.lower() not in " ".join(parts).lower()
    g.close()
    for p in (out / "prompt-store").rglob("*"):
        if p.is_file():
            assert SECRET.encode() not in p.read_bytes(), p
    for entry in PromptStore(out / "prompt-store").entries():
        assert SECRET not in entry["answer"]


def test_error_pages_are_read_bounded_too(server):
    c = ChatClient(server.base_url, None, max_response_bytes=4096, max_retries=0, backoff_s=0.0)
    server.push(Reply(status=400, stream=streamed_chat(256 * 1024 * 1024).stream))
    with pytest.raises(LLMError, match="HTTP 400"):
        c.complete(BODY)
    assert server.streamed < 32 * 1024 * 1024


def test_a_name_over_200_characters_is_unparsed_and_never_stored(server, tmp_path):
    g = grounder(server, tmp_path / "s")
    server.push(chat("Part: " + "x" * 300 + "\nReason: r"), chat("Part: " + "y" * 300 + "\nReason: r"))
    with pytest.raises(GroundingError) as info:
        g.choose_part("cut", "knife")
    assert info.value.status == Status.LLM_UNPARSED and "200 characters" in str(info.value)
    assert len(PromptStore(tmp_path / "s")) == 0
