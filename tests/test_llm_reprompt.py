"""The re-prompt loop and the paper's ablations (Table III) with the LLM grounder, through the real ground
and segment stages, a loopback LLM and a segmenter that knows only some part names."""

from __future__ import annotations

import pytest
from llm_server import LLMServer, NameSegmenter, PaperBrain, chat, stage_rows

from schemas.status import Status
from stages.ground.base import GROUNDERS
from stages.ground.stage import GroundStage
from stages.segment.stage import SegmentStage

TABLE = {
    ("cup", "contain"): ["top", "rim", "inner body"],  # the paper's example: "cup top" fails, "cup rim" ...
    ("knife", "cut"): ["blade", "edge"],
    ("mug", "grasp"): ["handle"],
}
KNOWN = {("cup", "inner body"), ("knife", "blade"), ("mug", "handle")}
CASES = [(["cup", "knife"], "contain"), (["knife", "cup"], "cut"), (["mug"], "grasp")]


@pytest.fixture
def server():
    with LLMServer(PaperBrain(TABLE)) as srv:
        yield srv


def run(server, tmp_path, mode="full", max_reprompts=2, known=KNOWN, cases=CASES):
    g = GROUNDERS.create("openai:test-model", base_url=server.base_url, store=str(tmp_path / "store"))
    seg = NameSegmenter(known)
    rows = stage_rows(tmp_path, cases)
    for stage in (GroundStage(g, mode), SegmentStage(seg, g, mode, max_reprompts)):
        stage.setup()
        rows = stage(rows)
    return rows, seg, g


def test_full_loop_keeps_every_name_reason_and_the_round(server, tmp_path):
    rows, seg, g = run(server, tmp_path)
    cup, knife, mug = rows
    assert cup["object_label"] == "cup" and cup["status"] == Status.PENDING.value
    assert cup["parts_tried"] == ["top", "rim", "inner body"]
    assert cup["part"] == "inner body" and cup["part_round"] == 2
    assert len(cup["part_reasons"]) == 3 and cup["part_reasons"][0] == "The top of the cup is used to contain."
    assert cup["mask"] is not None
    assert knife["part"] == "blade" and knife["part_round"] == 0 and mug["part"] == "handle"
    assert len(cup["prompt_keys"]) == 4  # object, part, two alternatives
    assert cup["grounding_source"] == "openai:test-model"
    # 3 object prompts + 3 part prompts + 2 alternatives prompts, each sent once
    assert len(server.requests) == 8 == len(set(server.prompts()))


def test_fewer_reprompts_give_no_part(server, tmp_path):
    rows, _, _ = run(server, tmp_path, max_reprompts=1)
    assert rows[0]["status"] == Status.NO_PART.value and rows[0]["parts_tried"] == ["top", "rim"]
    assert rows[0]["part_round"] == -1


def test_no_reprompt_ablation_asks_no_alternatives(server, tmp_path):
    rows, _, _ = run(server, tmp_path, mode="no_reprompt")
    assert rows[0]["status"] == Status.NO_PART.value and rows[0]["parts_tried"] == ["top"]
    assert rows[1]["part"] == "blade"
    assert not any("could be found under these names" in p for p in server.prompts())


def test_vlm_only_ablation_sends_nothing_to_the_llm(server, tmp_path):
    rows, seg, g = run(server, tmp_path, mode="vlm_only", known={("", "grasp")})
    assert server.requests == [] and g.usage()["requests"] == 0
    assert seg.asked == [("", "contain"), ("", "cut"), ("", "grasp")]
    assert [r["status"] for r in rows] == [Status.NO_PART.value, Status.NO_PART.value, Status.PENDING.value]


def test_an_unreadable_part_answer_becomes_llm_unparsed_for_that_record_only(tmp_path):
    # Answers keyed by the question (a batch's prompts go out concurrently): the mug's part prompt gets
    # two unreadable answers (the first one, then the corrective follow-up), the knife's a good one.
    good = PaperBrain({("mug", "grasp"): ["handle"], ("knife", "cut"): ["blade"]})

    def brain(body):
        if "Which part of the mug" in body["messages"][0]["content"]:
            return chat("really, a handle" if len(body["messages"]) > 1 else "a handle, I think")
        return good(body)

    with LLMServer(brain) as srv:
        rows, _, _ = run(srv, tmp_path, cases=[(["mug"], "grasp"), (["knife"], "cut")])
    assert rows[0]["status"] == Status.LLM_UNPARSED.value and "really, a handle" in rows[0]["llm_raw"]
    assert rows[1]["part"] == "blade"


def test_a_rerun_over_the_same_store_sends_no_request(server, tmp_path):
    run(server, tmp_path)
    n = len(server.requests)
    rows, _, g = run(server, tmp_path)
    assert len(server.requests) == n and g.usage()["store_hits"] == 8
    assert rows[0]["part"] == "inner body"
