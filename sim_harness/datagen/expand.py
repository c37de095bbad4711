"""Trace expansion, deterministic: each annotated step becomes 2-3 first-person planner sentences (seed appendix A.2,
step 4, with the structure the APIVOT prompt asks for): the planning intention, the key constraint, and why text or a
visual thought fits the step (the text-only style has no modality decision, so no third sentence). The final step
alone gets a closing sentence. Phrasings are drawn from banks with a generator seeded by (seed, example id), so a
dataset reads like varied reasoning and is still a pure function of its seed.
"""

from __future__ import annotations

import random
import zlib
from dataclasses import dataclass
from typing import Protocol, Sequence

from planner.grammar import PromptStyle
from apivot_client.task_language import Goal, category, format_list

from .skeleton import Subgoal


@dataclass(frozen=True)
class StepView:
    """A subgoal as one step of one example: its modality, and whether its object is already in hand at the start
    (a mid-episode example that begins right after a pick)."""

    subgoal: Subgoal
    visual_thought: bool
    held: bool = False


class Expander(Protocol):
    def expand(self, example_id: str, goal: Goal, steps: Sequence[StepView], style: PromptStyle) -> list[str]:
        """One text per step, in order; the last one ends with the closing sentence."""
        ...

    def expand_all(self, jobs: Sequence[tuple[str, Goal, Sequence[StepView], PromptStyle]]) -> list[list[str]]:
        """``expand`` over many examples (an expander may run them concurrently); results in input order."""
        ...

    def report(self) -> dict:
        """What the dataset's stats record about this expander."""
        ...


# ----------------------------------------------------------------------------------------------------------------
# Phrase banks. Slots: {obj} {target} {source} {region} {remaining} {have} {need} {food} {fraction} {left} {remain}.

_CONNECT_FIRST = ["", "", "First, ", "To begin, ", "To start, "]
_CONNECT_MIDDLE = ["", "", "Next, ", "Then ", "Now ", "After that, "]
_CONNECT_LAST = ["", "Finally, ", "Last, ", "Lastly, "]

_OPEN = [
    "{obj} is closed, so I need to open it before anything can go inside.",
    "I have to open {obj}; its door is shut and every placement inside depends on getting in.",
    "the door of {obj} is still closed, so opening it comes before any of the placements.",
    "I open {obj}, since nothing can be put inside while its door is closed.",
    "I need access to the interior of {obj}, which means opening its door.",
]

_CONTAIN = [
    "I pick up {obj} and place it inside {target}, moving one more goal object into storage.",
    "I take {obj} and put it inside {target}, since it is one of the objects the goal asks me to store.",
    "{obj} still has to end up in {target}, so I pick it up and place it there.",
    "I need to move {obj} into {target}; that is one of the goal placements.",
    "the next goal object is {obj}: I grasp it and set it inside {target}.",
    "I move {obj} from {source} into {target} to make progress on the goal.",
]
_CONTAIN_HELD = [
    "I am already holding {obj}, so what is left of this subgoal is placing it inside {target}.",
    "{obj} is in my hand, so I set it down inside {target} to finish this goal placement.",
    "since I am holding {obj} already, I only need to put it inside {target}.",
    "I still hold {obj}; placing it inside {target} completes this part of the goal.",
]
_SORT = [
    "I put {obj} into {target}, which keeps the {food}s together in one container.",
    "{obj} is a {food}, and the {food}s belong in {target}, so I pick it up and place it there.",
    "I place {obj} in {target}, the container that collects the {food}s.",
    "I move {obj} into {target} alongside the other {food}s.",
    "the next item to sort is {obj}; as a {food} it goes into {target}.",
]
_SORT_ASSIGN = [
    "I assign the {food}s to {target} and start by placing {obj} there.",
    "{obj} is the first {food} to sort, and I choose {target} as the container for the {food}s.",
    "I decide that the {food}s go into {target}, so I pick up {obj} and place it there first.",
    "to separate the two food types, I put {obj} into {target}, which makes it the {food} container.",
]
_SORT_HELD = [
    "I am holding {obj}, a {food}, so I place it into {target} with the other {food}s.",
    "{obj} is already in my hand; it goes into {target}, the {food} container.",
    "since I hold {obj} already, I set it into {target} to keep sorting the {food}s.",
]
_STORE = [
    "I pick up {obj} and place it inside {target} to store it as leftovers.",
    "the sorted container {obj} now has to go inside {target}, so I move it there.",
    "I store {obj} by placing it inside {target}.",
]
_STORE_HELD = [
    "I am holding {obj}, so I place it inside {target} to store it.",
    "{obj} is in my hand; placing it inside {target} stores it.",
]
_CLEAR = [
    "{obj} is sitting in {source} but is not one of the goal objects, so I take it out and set it on {target}.",
    "I clear {obj} out of {source} and put it on {target} to free up room.",
    "to make space in {source}, I move {obj} out onto {target}.",
    "{obj} is in the way inside {source}, so I relocate it to {target}.",
    "I remove {obj} from {source} and leave it on {target}, since it only takes up room there.",
]
_CLEAR_HELD = [
    "I am holding {obj}, which I took out of {source}, so I set it down on {target}.",
    "{obj} is already out of {source} and in my hand; I put it down on {target}.",
    "since I hold {obj} after taking it out of {source}, I place it on {target}, out of the way.",
]
_REPOSITION = [
    "I move {obj} from {source} to {target} so it is out of the way of the remaining placements.",
    "I reposition {obj} onto {target} before continuing with the goal.",
    "{obj} has to make way, so I pick it up and place it on {target}.",
]
_REPOSITION_HELD = [
    "I am holding {obj}, so I set it down on {target}, out of the way.",
    "{obj} is in my hand; I place it on {target} before going on.",
]

_PROGRESS_SOME = [" That leaves {left} to go.", " After it, {left} {remain}.", ""]
_PROGRESS_NONE = [" That is the last goal object.", ""]

# Every key-constraint sentence names "the key/main/binding constraint" and uses the cue words the evaluator's
# constraint-type reader looks for (sim_harness/evaluation/constraint_types.py), so a planner trained on these traces
# states its constraint type in words that can be read back.
_KEY_SYMBOLIC = [
    "The key constraint is an ordering dependency: the door must be open before anything can be placed inside {obj}.",
    "The main constraint is access rather than geometry, because the closed door blocks every placement into {obj}.",
    "The key constraint is a symbolic precondition; opening the door does not depend on any placement coordinates.",
    "The key constraint is object accessibility: until the door is open, the interior of {obj} cannot be reached.",
]
_KEY_CURRENT = [
    "The key constraint is spatial capacity: {obj} needs {fraction} of the free space left in {target}.",
    "The main constraint is space, since {obj} needs {fraction} of the free area that {target} still has.",
    "The key constraint is the free space in {target}: {obj} has to fit among what is already there without touching it.",
    "The binding constraint is room: {obj} is large compared with what is free in {target}, so I need a spot where it fits cleanly.",
    "The key constraint is the room still free in {target}, of which {obj} will occupy {fraction}.",
]
_KEY_FUTURE = [
    "The key constraint is keeping room for later: {remaining} still {have} to fit in {target} after this.",
    "The key constraint is downstream feasibility, because {target} must still hold {remaining} once {obj} is in.",
    "The main constraint is to preserve enough free space in {target} for {remaining}.",
    "The key constraint is the future fit: {remaining} {need} {fraction} of the room {obj} leaves in {target}.",
]
_KEY_FUTURE_ASSIGN = [
    "The key constraint is capacity for later placements: {target} has to take all the {food}s, {remaining} included, so the assignment depends on which container is large enough.",
    "The main constraint is downstream capacity, since {remaining} must fit in {target} too.",
    "The key constraint is whether {target} can hold every {food}, including {remaining}, which {have} yet to be placed.",
]
_KEY_CLEAR = [
    "The key constraint is room for the objects still to be placed: with {obj} inside, {source} could not hold {remaining}.",
    "The main constraint is downstream capacity, since {source} cannot hold {remaining} while {obj} takes up part of it.",
    "The key constraint is future feasibility: removing {obj} is what makes room for {remaining} in {source}.",
    "The key constraint is the space the remaining goal objects need, {fraction} of the free area in {source} as it is now.",
]
_KEY_LOOSE = [
    "There is plenty of free space in {target}, so the key constraint is not a tight one.",
    "No real constraint applies here, since {target} has room to spare.",
    "The key constraint is none in particular, since {obj} fits easily.",
    "Nothing constrains this placement much: {target} has plenty of room for {obj}.",
    "The main constraint hardly matters here, as there is plenty of room in {target}.",
]

_WHY_TEXT_SYMBOLIC = [
    "Text reasoning is enough, because the decision is symbolic and does not depend on where anything goes.",
    "I can settle this in language alone; there is no geometry to check.",
    "No visual check is needed, since opening the door is a discrete step.",
    "Reasoning in text suffices here because no placement has to be verified.",
]
_WHY_TEXT_LOOSE = [
    "The margin is comfortable, so I can reason about this in text without imagining the result.",
    "Since the fit is not in doubt, text reasoning is sufficient.",
    "I do not need to picture the outcome; the space is clearly enough.",
    "Text is enough for this step, as nothing about the placement is close.",
]
_WHY_TEXT_TIGHT = [
    "I will judge the fit in text from the scene as I see it now, without imagining the result.",
    "I reason about this placement in text, relying on the current view of {target}.",
    "Text reasoning will do here; the current image shows enough of {target} to choose the spot.",
]
_WHY_VT_CURRENT = [
    "I need to imagine the scene after the placement to verify that {obj} fits without colliding with anything.",
    "I should picture the result to check the fit before committing to a placement point.",
    "A post-action image will let me confirm that {obj} sits inside {target} cleanly.",
    "Visualising the outcome helps me make sure {obj} clears everything around it.",
]
_WHY_VT_FUTURE = [
    "I need a post-action image to check that the layout still leaves room for {remaining}.",
    "Picturing the scene after this placement lets me verify the free space left for the remaining objects.",
    "I will visualise the outcome to make sure the space that remains is enough for what comes next.",
    "A post-action image shows whether {target} can still take {remaining}.",
]
_WHY_VT_CLEAR = [
    "I will picture the scene with {obj} gone to confirm that {source} then has room for {remaining}.",
    "A post-action image lets me check how much space clearing {obj} frees in {source}.",
    "Imagining {source} without {obj} shows me whether the goal objects will fit afterwards.",
]
_WHY_VT_SYMBOLIC = [
    "I will still picture the scene with the door open, to ground the placements that follow.",
    "A post-action image of the opened {obj} helps me see its interior before placing anything.",
    "Imagining the open {obj} gives me a view of the free space I will be working with.",
]
_WHY_VT_LOOSE = [
    "I will picture the result anyway to keep track of how {target} fills up.",
    "A look at the post-action scene keeps the layout in view for the later steps.",
    "I imagine the outcome to keep the arrangement of {target} in mind.",
]

_CLOSE = {
    "containment": [
        "With this, every goal object is inside {region}, so the plan is complete and I can output the final answer.",
        "That completes the task; all the goal objects are stored, and I will now give the final plan.",
        "After this step the goal is met, so I am ready to write the final answer.",
    ],
    "sorting": [
        "With this, each food type sits in its own container, so the task is complete and I can output the final answer.",
        "That completes the sorting; I will now give the final plan.",
        "After this step every item is sorted, so I am ready to write the final answer.",
    ],
    "storing_leftovers": [
        "With this, the food is sorted and stored in {region}, so the task is complete and I can output the final answer.",
        "That completes the task, and I will now give the final plan.",
    ],
}
_CLOSE_GENERIC = [
    "This finishes the task, so I can output the final answer.",
    "The goal is satisfied after this step, and I will now write the final plan.",
]


def _fraction_words(ratio: float) -> str:
    if ratio >= 0.85:
        return "almost all"
    if ratio >= 0.6:
        return "most"
    if ratio >= 0.4:
        return "about half"
    if ratio >= 0.25:
        return "a good part"
    return "a small part"


def _count_words(n: int) -> str:
    words = ["no", "one", "two", "three", "four", "five", "six", "seven", "eight", "nine", "ten"]
    noun = "goal object" if n == 1 else "goal objects"
    return f"{words[n] if n < len(words) else n} {noun}"


def _sentence_case(text: str) -> str:
    return text[:1].upper() + text[1:] if text[:1].isalpha() and not _starts_with_name(text) else text


def _starts_with_name(text: str) -> bool:
    head = text.split(" ", 1)[0].rstrip(",.;:")
    return "_" in head  # object names are `<category>_<id>`; they are never re-cased


def _joined(connector: str, clause: str) -> str:
    if not connector:
        return _sentence_case(clause)
    if clause.startswith("I ") or clause.startswith("I'") or _starts_with_name(clause):
        return connector + clause
    return connector + clause[:1].lower() + clause[1:]


class TemplateExpander:
    """The deterministic expander: a pure function of (seed, example id, steps, style)."""

    def __init__(self, seed: int = 0) -> None:
        self.seed = seed

    def expand_all(self, jobs: Sequence[tuple[str, Goal, Sequence[StepView], PromptStyle]]) -> list[list[str]]:
        return [self.expand(*job) for job in jobs]

    def report(self) -> dict:
        return {"kind": "deterministic", "seed": self.seed}

    def expand(self, example_id: str, goal: Goal, steps: Sequence[StepView], style: PromptStyle) -> list[str]:
        rng = random.Random(zlib.crc32(f"expand:{self.seed}:{example_id}".encode()))
        goal_placements_after = _goal_placements_after(steps)
        texts = []
        for j, step in enumerate(steps):
            s = step.subgoal
            slots = _slots(goal, s)
            slots["left"] = _count_words(goal_placements_after[j])
            slots["remain"] = "remains" if goal_placements_after[j] == 1 else "remain"
            connector = rng.choice(_connectors(j, len(steps)))
            sentences = [_joined(connector, self._intention(rng, goal, step, goal_placements_after[j]).format(**slots))]
            sentences.append(_sentence_case(rng.choice(_key_bank(goal, s)).format(**slots)))
            if style == "apivot":
                sentences.append(_sentence_case(rng.choice(_why_bank(step)).format(**slots)))
            if j == len(steps) - 1:
                sentences.append(rng.choice(_CLOSE.get(goal.family, _CLOSE_GENERIC)).format(**slots))
            texts.append(" ".join(sentences))
        return texts

    @staticmethod
    def _intention(rng: random.Random, goal: Goal, step: StepView, left: int) -> str:
        s = step.subgoal
        if s.kind == "open":
            return rng.choice(_OPEN)
        if s.placement == "obstacle_clearing":
            return rng.choice(_CLEAR_HELD if step.held else _CLEAR)
        if s.placement == "repositioning":
            return rng.choice(_REPOSITION_HELD if step.held else _REPOSITION)
        if goal.family == "containment":
            bank = _CONTAIN_HELD if step.held else _CONTAIN
        elif s.object in goal.containers:  # storing leftovers: a sorted container goes into the fridge
            bank = _STORE_HELD if step.held else _STORE
        else:
            return rng.choice(_SORT_HELD if step.held else _SORT_ASSIGN if s.first_into_target else _SORT)
        return rng.choice(bank) + rng.choice(_PROGRESS_SOME if left else _PROGRESS_NONE)


def _connectors(j: int, n: int) -> list[str]:
    if n == 1:
        return [""]
    if j == 0:
        return _CONNECT_FIRST
    return _CONNECT_LAST if j == n - 1 else _CONNECT_MIDDLE


def _goal_placements_after(steps: Sequence[StepView]) -> list[int]:
    """For each step, how many goal placements the example still has after it."""
    flags = [s.subgoal.placement == "goal_placement" for s in steps]
    return [sum(flags[j + 1 :]) for j in range(len(steps))]


def _slots(goal: Goal, s: Subgoal) -> dict[str, str]:
    m = s.metrics
    future_ratio = m.future_tightness if m is not None else 0.0
    current_ratio = m.current_tightness if m is not None else 0.0
    return {
        "obj": s.object,
        "target": s.target or "",
        "source": s.source or "the counter",
        "region": goal.region or (s.target or ""),
        "remaining": format_list(s.remaining_goal_objects) or "the remaining goal objects",
        "food": category(s.object),
        "have": "has" if len(s.remaining_goal_objects) == 1 else "have",
        "need": "needs" if len(s.remaining_goal_objects) == 1 else "need",
        "fraction": _fraction_words(future_ratio if s.constraint_type == "future_geometric_feasibility" else current_ratio),
    }


def _key_bank(goal: Goal, s: Subgoal) -> list[str]:
    if s.constraint_type == "symbolic_precondition":
        return _KEY_SYMBOLIC
    if s.constraint_type == "unconstrained":
        return _KEY_LOOSE
    if s.constraint_type == "current_geometric":
        return _KEY_CURRENT
    if s.placement == "obstacle_clearing":
        return _KEY_CLEAR
    if goal.family != "containment" and s.object not in goal.containers and s.first_into_target:
        return _KEY_FUTURE_ASSIGN
    return _KEY_FUTURE


def _why_bank(step: StepView) -> list[str]:
    s = step.subgoal
    if s.constraint_type == "symbolic_precondition":
        return _WHY_VT_SYMBOLIC if step.visual_thought else _WHY_TEXT_SYMBOLIC
    if not step.visual_thought:
        return _WHY_TEXT_LOOSE if s.constraint_type == "unconstrained" else _WHY_TEXT_TIGHT
    if s.constraint_type == "unconstrained":
        return _WHY_VT_LOOSE
    if s.constraint_type == "current_geometric":
        return _WHY_VT_CURRENT
    return _WHY_VT_CLEAR if s.placement == "obstacle_clearing" else _WHY_VT_FUTURE
