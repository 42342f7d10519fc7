"""The paper's prompts and the parsing of their answers."""

from __future__ import annotations

import pytest

from stages.ground import prompts
from stages.ground.prompts import ParseError, parse_objects, parse_parts


def test_object_prompt_is_the_papers_verbatim_with_sorted_unique_objects():
    p = prompts.object_prompt("cut", ["spoon", "knife", "spoon", "bowl"])
    assert p == (
        "Your task is to cut. Which of these objects can do this task: bowl, knife, spoon\n"
        "Answer like the following:\n\nObjects:\nReason:"
    )
    assert p == prompts.object_prompt("cut", ["bowl", "spoon", "knife"])


def test_part_and_alternatives_prompts_keep_the_structure():
    p = prompts.part_prompt("wrap-grasp", "cup")
    assert p.startswith("Your task is to wrap-grasp. Which part of the cup can do this task?")
    assert p.endswith("Answer like the following:\n\nPart:\nReason:")
    a = prompts.alternatives_prompt("cut_with", "knife", ["edge", "blade"])
    assert a.startswith("Your task is to cut with. No part of the knife could be found")
    assert "under these names: blade, edge." in a
    assert a.endswith("Part:\nReason:")
    assert prompts.alternatives_prompt("cut", "knife", ["edge", "blade"]) == prompts.alternatives_prompt(
        "cut", "knife", ["blade", "edge"]
    )


def test_task_words():
    assert prompts.task_words("drink_with") == "drink with"
    assert prompts.task_words("wrap-grasp") == "wrap-grasp"


@pytest.mark.parametrize(
    "text, expected",
    [
        ("Objects: knife\nReason: it has a blade", ["knife"]),
        ("Objects: The knife and the scissors.\nReason: both cut", ["knife", "scissors"]),
        ("**Objects:** scissors, knife\n**Reason:** sharp", ["scissors", "knife"]),
        ("Objects:\n- knives\n- saw\nReason: blades", ["knife", "saw"]),
        ("objects: None\nreason: nothing here cuts", []),
        ("Objects: none of them\nReason: -", []),
        ("Objects: knife, hammer (not given)\nReason: x", ["knife"]),
        ("<think>Objects: saw? no.\n</think>\nObjects: knife\nReason: x", ["knife"]),
    ],
)
def test_parse_objects(text, expected):
    assert parse_objects(text, ["knife", "saw", "scissors", "spoon"]).names == expected


def test_parse_objects_keeps_the_reason_and_prefers_the_longer_name():
    # "coffee mug" names one object: the shorter "mug" inside it is not a second candidate (as "cutting
    # board" must not add "board").
    ans = parse_objects("Objects: coffee mug\nReason: it holds coffee\nand tea", ["mug", "coffee mug"])
    assert ans.names == ["coffee mug"]
    assert parse_objects("Objects: the coffee mug and the mug", ["mug", "coffee mug"]).names == ["coffee mug", "mug"]
    assert ans.reason == "it holds coffee\nand tea"


@pytest.mark.parametrize(
    "text",
    ["I think the knife would do.", "Objects: a laser\nReason: lasers cut", "Reason: only a reason", ""],
)
def test_parse_objects_rejects_answers_off_format(text):
    with pytest.raises(ParseError):
        parse_objects(text, ["knife", "spoon"])


@pytest.mark.parametrize(
    "text, expected",
    [
        ("Part: handle\nReason: held there", ["handle"]),
        ("Part: The mug's handle.\nReason: x", ["handle"]),
        ("Part: mug handle\nReason: x", ["handle"]),
        ("Part: the inner body of the mug\nReason: x", ["inner body"]),
        ("Part: handle or grip\nReason: x", ["handle", "grip"]),
        ("Part: none\nReason: it cannot", []),
    ],
)
def test_parse_part(text, expected):
    assert parse_parts(text, "mug").names == expected


def test_parse_alternatives_excludes_names_tried():
    ans = parse_parts("Part: rim, Top, lip, edge\nReason: names for the top", "cup", "alternatives",
                      exclude=["top"])
    assert ans.names == ["rim", "lip", "edge"]


def test_parse_part_rejects_a_sentence_and_a_missing_field():
    with pytest.raises(ParseError, match="not a name"):
        parse_parts("Part: the part that you hold in your hand while drinking\nReason: x", "mug")
    with pytest.raises(ParseError, match="no 'Part:'"):
        parse_parts("Handle.", "mug")


def test_json_answers():
    assert parse_objects('{"objects": ["knife"], "reason": "sharp"}', ["knife", "spoon"]).names == ["knife"]
    assert parse_parts('```json\n{"part": "blade", "reason": "r"}\n```', "knife").names == ["blade"]
    alt = parse_parts('{"parts": ["edge", "blade"], "reason": "r"}', "knife", "alternatives", exclude=["blade"])
    assert alt.names == ["edge"] and alt.reason == "r"


def test_truncated_json_is_a_parse_error():
    with pytest.raises(ParseError, match="does not parse"):
        parse_objects('{"objects": ["kni', ["knife"])
    with pytest.raises(ParseError, match="list of strings"):
        parse_objects('{"objects": 3, "reason": ""}', ["knife"])


def test_response_format_is_a_strict_json_schema():
    rf = prompts.response_format("alternatives")
    assert rf["type"] == "json_schema"
    schema = rf["json_schema"]["schema"]
    assert rf["json_schema"]["strict"] is True
    assert schema["required"] == ["parts", "reason"] and schema["additionalProperties"] is False
