"""The run's grounder actor under local Ray: one grounder, coalesced questions, errors that cross back."""

from __future__ import annotations

import pickle
import threading

import pytest
from llm_server import LLMServer, PaperBrain, Reply, chat

from schemas.status import Status
from stages.ground.base import GroundingError

TABLE = {("knife", "cut"): ["blade", "edge"], ("mug", "contain"): ["inner body", "interior"]}


@pytest.fixture
def actor_env(ray_local, tmp_path):
    from pipeline.grounder_actor import RemoteGrounder, start_grounder_actor, stop_grounder_actor

    with LLMServer(PaperBrain(TABLE, slow_s=0.3)) as srv:
        opts = {"base_url": srv.base_url, "store": str(tmp_path / "store"), "backoff_s": 0.01, "max_retries": 1}
        handle = start_grounder_actor(f"test-{tmp_path.name}", "openai:test-model", opts)
        try:
            yield srv, handle, RemoteGrounder
        finally:
            stop_grounder_actor(handle)


def test_workers_asking_the_same_question_at_once_cause_one_request(actor_env):
    srv, handle, RemoteGrounder = actor_env
    workers = [pickle.loads(pickle.dumps(RemoteGrounder(handle))) for _ in range(6)]
    out: list = []
    threads = [threading.Thread(target=lambda w=w: out.append(w.choose_part("cut", "knife"))) for w in workers]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert [c.parts for c in out] == [["blade"]] * 6
    assert len(srv.requests) == 1
    usage = workers[0].usage()
    assert usage["requests"] == 1 and usage["actor_calls"] == 6
    assert usage["actor_coalesced"] + usage["memo_hits"] == 5


def test_the_proxy_memoises_per_worker_and_keeps_the_protocol(actor_env):
    srv, handle, RemoteGrounder = actor_env
    g = RemoteGrounder(handle)
    assert g.source == "openai:test-model" and g.info()["model"] == "test-model"
    a = g.choose_objects("contain", ["knife", "mug"])
    a.objects.append("mutated")  # a caller's change must not leak into the memo
    b = g.choose_objects("contain", ["knife", "mug"])
    assert b.objects == ["mug"] and g.memo_hits == 1
    assert g.alternatives("contain", "mug", ["inner body"]).parts == ["interior"]
    assert len(srv.requests) == 2


def test_grounding_errors_cross_back_with_status_and_raw(actor_env):
    srv, handle, RemoteGrounder = actor_env
    srv.push(chat("no idea"), chat("still no idea"))
    g = RemoteGrounder(handle)
    with pytest.raises(GroundingError) as info:
        g.choose_part("contain", "mug")
    assert info.value.status == Status.LLM_UNPARSED and "still no idea" in info.value.raw
    srv.push(Reply(status=500, body=""), Reply(status=500, body=""))
    with pytest.raises(GroundingError) as info:
        g.choose_part("cut", "knife")
    assert info.value.status == Status.LLM_ERROR
    assert g.choose_part("cut", "knife").parts == ["blade"]  # a server failure is not remembered


def test_a_bad_option_fails_in_the_driver(ray_local):
    from pipeline.grounder_actor import start_grounder_actor

    with pytest.raises(Exception, match="unknown key 'nope'"):
        start_grounder_actor("bad-options", "openai:m", {"nope": 1})


def test_the_drivers_key_reaches_the_actor_but_no_option_or_store(ray_local, tmp_path, monkeypatch):
    from pipeline.grounder_actor import RemoteGrounder, start_grounder_actor, stop_grounder_actor

    secret = "sk-actor-test-SECRET-42"
    monkeypatch.setenv("MY_LLM_KEY", secret)  # set after Ray's workers started
    with LLMServer(PaperBrain(TABLE)) as srv:
        opts = {"base_url": srv.base_url, "store": str(tmp_path / "store"), "api_key_env": "MY_LLM_KEY"}
        handle = start_grounder_actor(f"secret-{tmp_path.name}", "openai:test-model", opts)
        try:
            g = RemoteGrounder(handle)
            assert g.choose_part("cut", "knife").parts == ["blade"]
            assert srv.headers[0]["Authorization"] == f"Bearer {secret}"
            assert secret not in repr(g.info()) and secret not in repr(opts)
        finally:
            stop_grounder_actor(handle)
    for p in (tmp_path / "store").rglob("*"):
        if p.is_file():
            assert secret.encode() not in p.read_bytes()


def test_prefetch_asks_a_batch_of_questions_at_once(actor_env):
    import time

    srv, handle, RemoteGrounder = actor_env  # the brain takes 0.3 s per request
    g = RemoteGrounder(handle)
    calls = [("choose_part", ("cut", "knife")), ("choose_part", ("contain", "mug")),
             ("choose_objects", ("cut", ["knife", "mug"])), ("alternatives", ("contain", "mug", ["inner body"])),
             ("choose_part", ("cut", "knife"))]
    t = time.perf_counter()
    g.prefetch(calls)
    wall = time.perf_counter() - t
    assert len(srv.requests) == 4 and wall < 4 * 0.3
    assert g.choose_part("contain", "mug").parts == ["inner body"]
    assert g.choose_objects("cut", ["knife", "mug"]).objects == ["knife"]
    assert g.usage()["actor_calls"] == 4 and g.memo_hits == 2
