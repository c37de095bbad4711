"""The planning prompts, filled from a request — and read back.

Two styles (what the answer looks like): ``apivot`` asks for a ``<think>`` trace with visual thoughts, then an
``<answer>``; ``text`` for reasoning, then ``Answer:``. Two templates of each (how the instructions are worded):
``seed`` is the seed's wording (appendix D.2), verbatim, so a model trained here and the seed's baselines see the
same instructions; ``compact`` states the same fields (goal, primitive actions, object points, facts, arms) and the
same answer format in ~150 tokens instead of ~700. A checkpoint's manifest names its template; the 8B keeps the
seed's, a tiny model may train on the compact one, since its fixed instructions are most of every training
sequence and carry nothing a model trained on this task needs. ``parse_prompt`` inverts ``build_prompt`` (the
OpenAI-compatible route receives filled prompts), using the same templates so the two directions cannot drift.
"""

from __future__ import annotations

import re
import string
from typing import Literal, Optional, Sequence

from apivot_client.models import PRIMITIVE_OPS, PRIMITIVE_SIGNATURES, SceneObject
from apivot_client.task_language import parse_fact

from .errors import PlanRequestError
from .grammar import PromptStyle, format_actions_for_prompt

_HEADER = """You are given an input image of a kitchen world scene. Your task is to reason about the image and plan a sequence of actions that accomplishes the following goal:
"{goal}".
Respond with actions in a formal language defined by the following primitive actions: {set_of_actions}.
Each line must contain exactly ONE action.

Scene Objects:
Objects referenced in the actions must come from the following list. Each name is formatted as '<object_category>_<instance_id>'. Each object is paired with the position of its center in the format [x, y] (normalized to 0-1000):
{object_id_to_points}

{task_constraints}

Planning Guidelines:
You are a mobile robot with {n_arms} arms. You must obey the following commonsense rules:
1. You must have at least one empty hand before you can pick up an object.
2. You can only take actions on objects listed above.
3. You should aim to achieve the goal with the minimum number of actions.
"""

APIVOT_PROMPT = (
    _HEADER
    + """
Answer Format:
You must output exactly two sections:
<think>...</think>
<answer>...</answer>

--------------------------------

1) <think> section:

In the <think> section, you must produce a structured planning trace as an ordered sequence of reasoning steps written in the format:

Step k: ...

Each step should describe the next planning subgoal required to complete the task. Each step should include reasoning about the following:

1. Planning intention: State what must be decided or done next and how it contributes to achieving the goal.

2. Key constraint:
Identify the most important constraint affecting this step. Examples include:
- spatial capacity
- object accessibility
- ordering dependencies
- none

3. Modality decision:
Decide whether this step requires visual verification or whether text reasoning is sufficient.

4. Justification:
Explain WHY that modality choice is appropriate.

--------------------------------

Image representation rule:

If visual verification is required for a step, you must emit an image representation immediately after the reasoning for that step.

Correct structure example:

Step 2: I need to determine whether the container still has enough space for the remaining goal objects. The key constraint is preserving sufficient free space for future placements. I need a post-action image to verify that the remaining layout will leave enough free space for the other objects to fit. <IMAGE_START><IMAGE_PAD>...<IMAGE_END>

--------------------------------

2) <answer> section:

Output the final plan as a list of primitive actions.

Requirements:
- One action per line
- Use only the formal primitive action language
- Do not include reasoning here
- The plan must be consistent with the reasoning in <think>

--------------------------------

Final rules:

- Your output must follow EXACTLY this structure:
<think>...</think>
<answer>...</answer>

- Do NOT include anything outside these sections.
- Do NOT include explanations outside <think>.
- Do NOT include reasoning inside <answer>.
- Ensure the reasoning and plan are consistent."""
)

TEXT_PROMPT = (
    _HEADER
    + """
Output Format:
First, write step-by-step reasoning about how to complete the task, including task decomposition, subgoal setting, and action sequencing. Each step should focus on planning the next planning subgoal required to complete the task, and reasoning about what must be decided or done next and how it contributes to achieving the goal.

Then, write "Answer:" on its own line, followed by the final plan as a list of actions with one action per line."""
)

_COMPACT_HEADER = """Goal: "{goal}"
Actions: {set_of_actions}
Objects, center [x, y] in 0-1000:
{object_id_to_points}

{task_constraints}

Arms: {n_arms}
"""

COMPACT_APIVOT_PROMPT = (
    _COMPACT_HEADER
    + """Answer: <think>Step k: intention, key constraint, modality (a visual thought after the step when a placement must be verified)</think><answer>one action per line</answer>"""
)

COMPACT_TEXT_PROMPT = (
    _COMPACT_HEADER
    + """Answer: step-by-step reasoning, then "Answer:" on its own line and one action per line."""
)

PromptTemplate = Literal["seed", "compact"]
PROMPT_TEMPLATES: tuple[str, ...] = ("seed", "compact")
TEMPLATES: dict[tuple[str, str], str] = {
    ("apivot", "seed"): APIVOT_PROMPT,
    ("text", "seed"): TEXT_PROMPT,
    ("apivot", "compact"): COMPACT_APIVOT_PROMPT,
    ("text", "compact"): COMPACT_TEXT_PROMPT,
}


def listed_point(obj: SceneObject) -> tuple[int, int]:
    """An object's point as the prompt's object list writes it: rounded to integers."""
    return round(obj.point[0]), round(obj.point[1])


def listed_points(objects: Sequence[SceneObject]) -> dict[str, tuple[int, int]]:
    return {o.name: listed_point(o) for o in objects}


Occupants = Sequence[tuple[str, tuple[int, int]]]


def format_point(name: str, point: tuple[int, int]) -> str:
    return f"{name}: [{restatement_completion(point)}"


def restatement_completion(point: tuple[int, int], occupants: Optional[Occupants] = None) -> str:
    """What follows ``NAME: [`` where the object list (or a restatement) writes a point: the part the runtime writes.
    With ``occupants`` (a restatement of what is already in or on NAME), their points follow: ``, holding bowl_2:
    [764, 443]`` or ``, holding nothing``."""
    text = f"{point[0]}, {point[1]}]"
    if occupants is None:
        return text
    held = ", ".join(format_point(name, p) for name, p in occupants)
    return f"{text}, holding {held or 'nothing'}"


def occupants_by_target(
    objects: Sequence[SceneObject], constraints: Sequence[str]
) -> dict[str, list[tuple[str, tuple[int, int]]]]:
    """For each object the request's facts put something directly inside or on (``bowl_2 is inside minifridge_1``),
    those things with their listed points, in the object list's order. Objects the list does not have are left
    out; the facts are read once for every target."""
    holders: dict[str, set[str]] = {}
    for line in constraints:
        fact = parse_fact(line)
        if fact is not None and fact.kind in ("inside", "on") and fact.other is not None:
            holders.setdefault(fact.subject, set()).add(fact.other)
    out: dict[str, list[tuple[str, tuple[int, int]]]] = {}
    for o in objects:
        for holder in holders.get(o.name, ()):
            out.setdefault(holder, []).append((o.name, listed_point(o)))
    return out


def format_objects(objects: Sequence[SceneObject]) -> str:
    """The prompt's {object_id_to_points}: one ``name: [x, y]`` line per object, rounded to integers."""
    return "\n".join(format_point(o.name, listed_point(o)) for o in objects)


# A restatement: a step's text ending with its target's listed point, in the object list's own words
# (``Target minifridge_1: [219, 540].``; ``datagen variant --restate-points``). A checkpoint trained on such traces
# (planner.json ``restated_points``) has the runtime write the digits after ``Target NAME: [`` from the request's
# object list (planner.policy): the tiny planners learn where the restatement goes but not to copy its digits.
# ``--restate-occupants`` (planner.json ``restated_occupants``) goes on with what the request's facts put in or on the
# target and their points (``Target minifridge_1: [219, 540], holding bowl_2: [251, 511].``), the runtime writing
# that part too: where a place must not go is then in the trace, next to where the answer's point is written.
RESTATEMENT_OPENED = re.compile(r"Target ([A-Za-z0-9_.\-]+): \[\Z")


def restatement(name: str, point: tuple[int, int], occupants: Optional[Occupants] = None) -> str:
    return f"Target {name}: [{restatement_completion(point, occupants)}."


CONSTRAINTS_TITLE = "Task Constraints:"


def format_constraints(constraints: Sequence[str]) -> str:
    """The prompt's {task_constraints}: a titled list, or a plain statement that there are none."""
    if not constraints:
        return f"{CONSTRAINTS_TITLE}\nnone"
    return f"{CONSTRAINTS_TITLE}\n" + "\n".join(f"- {c}" for c in constraints)


def build_prompt(
    style: PromptStyle,
    *,
    goal: str,
    objects: Sequence[SceneObject],
    constraints: Sequence[str] = (),
    n_arms: int = 1,
    actions: Sequence[str] | None = None,
    template: PromptTemplate = "seed",
) -> str:
    """Fill the style's template from a request's fields."""
    return TEMPLATES[style, template].format(
        goal=goal,
        set_of_actions=format_actions_for_prompt(actions or PRIMITIVE_OPS),
        object_id_to_points=format_objects(objects),
        task_constraints=format_constraints(constraints),
        n_arms=n_arms,
    )


# ----------------------------------------------------------------------------------------------------------------
# Reading a filled prompt back


class PromptParseError(PlanRequestError):
    """Text that is not one of the two templates as ``build_prompt`` fills them."""


def _template_pattern(template: str) -> re.Pattern:
    parts, seen = [], set()
    for literal, name, _spec, _conversion in string.Formatter().parse(template.strip()):
        parts.append(re.escape(literal))
        if name:
            parts.append(f"(?P={name})" if name in seen else f"(?P<{name}>.*?)")
            seen.add(name)
    return re.compile("".join(parts), re.DOTALL)


_PROMPT_PATTERNS = {key: _template_pattern(template) for key, template in TEMPLATES.items()}
_OBJECT_LINE = re.compile(r"^\s*(?P<name>[^:\s]+)\s*:\s*\[\s*(?P<x>[^,\]]+?)\s*,\s*(?P<y>[^,\]]+?)\s*\]\s*$")


def parse_prompt(text: str) -> dict:
    """The request fields (style, template, goal, objects, constraints, n_arms, actions) of a prompt filled from a
    template. Values come back as text (points, n_arms) for the caller's request model to validate and coerce.
    """
    found = [(key, m) for key, p in _PROMPT_PATTERNS.items() if (m := p.fullmatch(text.strip()))]
    if not found:
        raise PromptParseError("the text is not one of the planning prompts (planner.prompts)")
    (style, template), match = found[0]
    ops = sorted(
        (match["set_of_actions"].find(sig), op)
        for op, sig in PRIMITIVE_SIGNATURES.items()
        if sig in match["set_of_actions"]
    )
    objects = []
    for line in match["object_id_to_points"].splitlines():
        parsed = _OBJECT_LINE.match(line)
        if parsed is None:
            raise PromptParseError(f"object line is not 'name: [x, y]': {line!r}")
        objects.append({"name": parsed["name"], "point": [parsed["x"], parsed["y"]]})
    constraints_text = match["task_constraints"].strip()
    if not constraints_text.startswith(CONSTRAINTS_TITLE):
        raise PromptParseError(f"the constraints section must start with {CONSTRAINTS_TITLE!r}")
    body = constraints_text[len(CONSTRAINTS_TITLE) :].strip()
    constraints = [] if body == "none" else [line.strip().removeprefix("- ").strip() for line in body.splitlines()]
    return {
        "style": style,
        "template": template,
        "goal": match["goal"],
        "objects": objects,
        "constraints": [c for c in constraints if c],
        "n_arms": match["n_arms"],
        "actions": [op for _, op in ops] or None,
    }
