"""One normalisation of names (objects, parts, tasks), used by the prompts, the answer parser and the
detection lookup, so that a name the LLM writes back in another form still maps to the exact vocabulary
name (AGD20K's `baseball_bat`, a manifest's `coffee  mug`).

`readable(name)` is the form shown to the LLM ("baseball bat"); `name_key(name)` is the form compared:
case, spaces / underscores / hyphens, a leading article, a plural "s" and surrounding quotes or
punctuation do not count.
"""

from __future__ import annotations

import re
import unicodedata
from collections.abc import Iterable

_EDGE = "\"'`“”‘’«».,;:!?()[]{}<>*#"
_SEPARATORS = re.compile(r"[\s_\-]+")
_ARTICLE = re.compile(r"^(?:the|a|an)\s+")


def readable(name: str) -> str:
    """`baseball_bat` -> "baseball bat"; `coffee  mug` -> "coffee mug"; `wrap-grasp` stays."""
    return " ".join(str(name).replace("_", " ").split())


def _singular(word: str) -> str:
    if len(word) > 4 and word.endswith("ies"):
        return word[:-3] + "y"
    if re.search(r"(?:ss|x|z|ch|sh)es$", word):
        return word[:-2]
    if len(word) > 2 and word.endswith("s") and not word.endswith("ss"):
        return word[:-1]
    return word


def name_key(name: str) -> str:
    """The comparable form of a name: "The Baseball-Bats." and `baseball_bat` give "baseball bat"."""
    s = unicodedata.normalize("NFKC", str(name)).lower().strip()
    prev = None
    while s != prev:
        prev = s
        s = s.strip().strip(_EDGE)
    s = _SEPARATORS.sub(" ", s).strip()
    s = _ARTICLE.sub("", s)
    words = s.split()
    if not words:
        return ""
    words[-1] = _singular(words[-1])
    return " ".join(words)


def same_name(a: str, b: str) -> bool:
    return name_key(a) == name_key(b)


def lookup(names: Iterable[str]) -> dict[str, str]:
    """{name_key: the first name given with that key}: maps any written form back to the given name."""
    out: dict[str, str] = {}
    for n in names:
        out.setdefault(name_key(n), n)
    return out
