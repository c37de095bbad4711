"""The task language every planner is told: goal sentences and symbolic fact lines (part of the /plan contract).

The harness writes goals and the request's ``constraints`` in these forms; the prompts show them verbatim; the
symbolic baseline (Fast Downward) parses them back. One module owns both directions so the forms cannot drift; it
lives with the contract so that the harness, the server's planners and any client read the same module.

Goal sentences, one per task family:
- containment:        ``Place bowl_1, bowl_2 and bowl_3 inside minifridge_1.``
- sorting:            ``Sort zucchini_1, tomato_1 and tomato_2 by food type into braiser_1 and braiser_2, one food
                        type per container.``
- storing leftovers:  the sorting sentence, then ``, then store braiser_1 and braiser_2 inside minifridge_1.``

Fact lines (``constraints``):
- ``minifridge_1 door is closed`` / ``minifridge_1 door is open``
- ``bowl_2 is inside minifridge_1``
- ``tomato_1 is on counter_1``
- ``carrot_1 is held``
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Literal, Sequence

from .errors import PlanRequestError

Family = Literal["containment", "sorting", "storing_leftovers"]
_NAME = r"[A-Za-z][A-Za-z0-9_]*"


class GoalParseError(PlanRequestError):
    """A goal sentence that is not one of the task language's forms."""

    field = "goal"


def category(name: str) -> str:
    """``zucchini_2`` -> ``zucchini``: the object category (for food, its type)."""
    head, sep, tail = name.rpartition("_")
    return head if sep and tail else name


def format_list(names: Sequence[str]) -> str:
    names = list(names)
    if len(names) <= 1:
        return "".join(names)
    return ", ".join(names[:-1]) + " and " + names[-1]


def _parse_list(text: str) -> list[str]:
    parts = [p.strip() for p in re.split(r",|\band\b", text) if p.strip()]
    bad = [p for p in parts if not re.fullmatch(_NAME, p)]
    if bad or not parts:
        raise GoalParseError(f"not a list of object names: {text!r}")
    return parts


@dataclass(frozen=True)
class Goal:
    family: Family
    objects: tuple[str, ...]  # goal objects: bowls to store, or food to sort
    containers: tuple[str, ...] = ()  # sorting: the two containers
    region: str | None = None  # containment / storing: the storage region (e.g. minifridge_1)

    def sentence(self) -> str:
        if self.family == "containment":
            return f"Place {format_list(self.objects)} inside {self.region}."
        sort = (
            f"Sort {format_list(self.objects)} by food type into {self.containers[0]} and {self.containers[1]}, "
            "one food type per container"
        )
        if self.family == "sorting":
            return sort + "."
        return sort + f", then store {self.containers[0]} and {self.containers[1]} inside {self.region}."


_CONTAIN = re.compile(rf"^place (?P<objs>.+?) inside (?P<region>{_NAME})\.?$", re.IGNORECASE)
_SORT = re.compile(
    rf"^sort (?P<objs>.+?) by food type into (?P<c1>{_NAME}) and (?P<c2>{_NAME}), one food type per container"
    rf"(?:, then store (?P<s1>{_NAME}) and (?P<s2>{_NAME}) inside (?P<region>{_NAME}))?\.?$",
    re.IGNORECASE,
)


def parse_goal(sentence: str) -> Goal:
    """Parse a goal sentence back into a Goal; raises GoalParseError naming what is wrong."""
    text = " ".join(sentence.split())
    if m := _CONTAIN.match(text):
        return Goal("containment", tuple(_parse_list(m["objs"])), region=m["region"])
    if m := _SORT.match(text):
        objects = tuple(_parse_list(m["objs"]))
        containers = (m["c1"], m["c2"])
        if m["region"] is None:
            return Goal("sorting", objects, containers)
        if {m["s1"], m["s2"]} != set(containers):
            raise GoalParseError(f"the containers to store ({m['s1']}, {m['s2']}) are not the sorting containers")
        return Goal("storing_leftovers", objects, containers, region=m["region"])
    raise GoalParseError(
        "goal sentence not recognised: expected 'Place <objects> inside <region>.' or "
        "'Sort <objects> by food type into <container> and <container>, one food type per container[, then store "
        "... inside <region>].'"
    )


# ----------------------------------------------------------------------------------------------------------------
# Facts


@dataclass(frozen=True)
class Fact:
    kind: Literal["door_closed", "door_open", "inside", "on", "held"]
    subject: str
    other: str | None = None

    def line(self) -> str:
        return {
            "door_closed": f"{self.subject} door is closed",
            "door_open": f"{self.subject} door is open",
            "inside": f"{self.subject} is inside {self.other}",
            "on": f"{self.subject} is on {self.other}",
            "held": f"{self.subject} is held",
        }[self.kind]


_FACTS = [
    (re.compile(rf"^(?P<s>{_NAME}) door is closed$", re.IGNORECASE), "door_closed"),
    (re.compile(rf"^(?P<s>{_NAME}) door is open$", re.IGNORECASE), "door_open"),
    (re.compile(rf"^(?P<s>{_NAME}) is inside (?P<o>{_NAME})$", re.IGNORECASE), "inside"),
    (re.compile(rf"^(?P<s>{_NAME}) is on (?P<o>{_NAME})$", re.IGNORECASE), "on"),
    (re.compile(rf"^(?P<s>{_NAME}) is held$", re.IGNORECASE), "held"),
]


def parse_fact(line: str) -> Fact | None:
    """Parse one constraint line; None when it is not one of the fact forms (free text is allowed)."""
    text = " ".join(line.split()).rstrip(".")
    for pattern, kind in _FACTS:
        if m := pattern.match(text):
            return Fact(kind, m["s"], m.groupdict().get("o"))  # type: ignore[arg-type]
    return None
