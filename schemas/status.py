"""Record statuses. `ok` is the only success; FAILED are the ones where the run could not label the item
(`oval label` exits 1 when one appears; with --strict, on any status but `ok`)."""

from __future__ import annotations

from enum import StrEnum


class Status(StrEnum):
    PENDING = "pending"  # still flowing through the stages; never written
    OK = "ok"
    NO_OBJECT = "no_object"  # no detection, or the grounder chose none of the detected objects
    NO_PART = "no_part"  # every part name tried gave no mask
    NO_GRASP = "no_grasp"  # a mask, but no grasp could be proposed on it
    LLM_UNPARSED = "llm_unparsed"  # the LLM's answer could not be parsed, even after a follow-up
    LLM_ERROR = "llm_error"  # the LLM server failed past the retry budget
    BAD_INPUT = "bad_input"  # an input file is missing, corrupt or inconsistent
    ERROR = "error"  # a bug or an unexpected failure inside a stage
    REJECTED = "rejected"  # a reviewer rejected the label (`oval import`: Label Studio, COCO, decisions)


# The item could not be labelled (a broken input, a failed server, a bug), as opposed to an answer that there
# is no object, part or grasp to label.
FAILED = frozenset({Status.BAD_INPUT, Status.LLM_ERROR, Status.ERROR})
