"""Grounding on the datasets' real names: every UMD and AGD20K (object, task) pair through the loopback
chat-completions server, in both answer formats, with the names written back in many forms."""

from __future__ import annotations

import json
import re

import pytest
from llm_server import LLMServer, chat

from schemas.vocab import AGD20K_OBJECTS, AGD20K_SEEN, UMD_CATEGORIES, umd_tasks
from stages.ground import prompts
from stages.ground.base import GROUNDERS
from stages.ground.names import name_key, readable
from stages.ground.stage import GroundStage

_OBJ = re.compile(r"Your task is to (.+?)\. Which of these objects can do this task: (.+?)\n")
_PART = re.compile(r"Which part of the (.+?) can do this task\?")


def written(name: str, form: int) -> str:
    """A vocabulary name as an LLM might write it back."""
    r = readable(name)
    return [
        r,
        name.replace(" ", "_"),
        r.title(),
        f"the {r}",
        r if r.endswith("s") else r + "s",
        f'"{r}"',
        r.replace(" ", "-"),
        r.upper() + ".",
    ][form % 8]


class EchoBrain:
    """Chooses every listed object (each written in a rotating form) and answers a part for any object."""

    def __init__(self) -> None:
        self.shown: list[str] = []

    def __call__(self, body: dict) -> object:
        prompt = body["messages"][0]["content"]
        structured = body.get("response_format", {}).get("type") == "json_schema"
        if m := _OBJ.search(prompt):
            shown = [o.strip() for o in m.group(2).split(",")]
            self.shown.extend(shown)
            chosen = [written(o, i) for i, o in enumerate(shown)]
            if structured:
                return chat(json.dumps({"objects": chosen, "reason": "all of them"}))
            return chat(f"Objects: {', '.join(chosen)}\nReason: all of them")
        m = _PART.search(prompt)
        assert m, prompt
        obj = m.group(1)
        part = f"{written(obj, len(obj) % 7)}'s handle"  # any form but the one with a full stop
        if structured:
            return chat(json.dumps({"part": part, "reason": "one holds it there"}))
        return chat(f"Part: {part}\nReason: one holds it there")


def _pairs() -> dict[str, list[tuple[str, str]]]:
    umd = [(obj, task) for obj in UMD_CATEGORIES for task in umd_tasks(obj)]
    agd = [(obj, task) for obj in AGD20K_OBJECTS for task in AGD20K_SEEN]  # a superset of the real pairs
    return {"umd": umd, "agd20k": agd}


@pytest.mark.parametrize("structured", [False, True], ids=["text", "json"])
def test_every_dataset_pair_grounds_to_the_exact_vocabulary_name(structured: bool) -> None:
    brain = EchoBrain()
    grounded = 0
    with LLMServer(brain) as srv:
        g = GROUNDERS.create("openai:test-model", base_url=srv.base_url, store="none",
                             structured_output=structured, backoff_s=0.01)
        for pairs in _pairs().values():
            objects = sorted({o for o, _ in pairs})
            for task in sorted({t for _, t in pairs}):
                want = {o for o, t in pairs if t == task}
                choice = g.choose_objects(task, objects)
                assert set(choice.objects) == set(objects), task  # every listed name maps back exactly
                grounded += len(want & set(choice.objects))
            for obj in objects:
                task = next(t for o, t in pairs if o == obj)
                assert g.choose_part(task, obj).parts == ["handle"], obj
        g.close()
    assert grounded == sum(len(p) for p in _pairs().values())
    # The LLM saw readable names only, never an identifier.
    assert brain.shown and all("_" not in s for s in brain.shown)
    assert "baseball bat" in brain.shown and "wine glass" in brain.shown


def test_prompts_show_readable_names() -> None:
    p = prompts.object_prompt("cut_with", ["tennis_racket", "baseball_bat"])
    assert "Your task is to cut with." in p and ": baseball bat, tennis racket\n" in p
    assert "Which part of the hot dog can" in prompts.part_prompt("eat", "hot_dog")
    alt = prompts.alternatives_prompt("hit", "golf_clubs", ["club_head"])
    assert "No part of the golf clubs could be found under these names: club head." in alt


@pytest.mark.parametrize(
    "answer, expected",
    [
        ("Objects: baseball bat", ["baseball_bat"]),
        ("Objects: Baseball_Bat", ["baseball_bat"]),
        ("Objects: the cell phones.", ["cell_phone"]),
        ('Objects: "wine glass", hot-dog', ["wine_glass", "hot_dog"]),
        ("Objects: golf club", ["golf_clubs"]),
        ("Objects: cutting board", ["cutting board"]),
        ("Objects: the coffee mug", ["coffee  mug"]),
    ],
)
def test_answers_map_back_to_the_given_names(answer: str, expected: list[str]) -> None:
    given = ["baseball_bat", "cell_phone", "wine_glass", "hot_dog", "golf_clubs", "board", "cutting board",
             "coffee  mug", "mug"]
    assert prompts.parse_objects(answer, given).names == expected


def test_name_key_ignores_form_but_keeps_names_apart() -> None:
    assert name_key("The Baseball-Bats.") == name_key("baseball_bat") == "baseball bat"
    assert name_key("  coffee  mug ") == name_key("coffee mug")
    keys = [name_key(o) for o in AGD20K_OBJECTS]
    assert len(set(keys)) == len(AGD20K_OBJECTS)  # no two vocabulary names collapse into one


def test_the_ground_stage_finds_a_detection_written_in_another_form() -> None:
    class Answers:
        spec = source = "fixed"

        def setup(self) -> None: ...

        def choose_objects(self, task, objects):
            from stages.ground.base import ObjectChoice

            return ObjectChoice(["coffee mug"], "it holds coffee")

    row = {"task": "contain", "status": "pending", "prompt_keys": [], "stage_ms": {},
           "detections": [{"label": "coffee  mug", "score": 0.9, "box": [0, 0, 4, 4]}]}
    from stages.ground.cached import cached

    GroundStage(cached(Answers())).process([row])  # the stages get a grounder behind the one cache
    assert row["status"] == "pending" and row["object_label"] == "coffee  mug"
    assert row["object_candidates"] == ["coffee  mug"]
