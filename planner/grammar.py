"""The trace and action grammar, both ways.

Parsing: a planner's raw output becomes reasoning steps (with their visual-thought spans), validated actions and
the answer lines that failed, each with its reason. Rendering: reference traces are written in exactly the form the
parser reads, so a dataset and a planner can never disagree on the format.

Two output styles exist (seed appendix D.2):
- ``apivot``: ``<think>Step 1: ... <|vt_start|><|vt_pad|>*K<|vt_end|> Step 2: ...</think><answer>\\n...\\n</answer>``
- ``text``: ``Step 1: ...`` reasoning, then a line ``Answer:``, then one action per line.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Iterable, Literal, Sequence

from apivot_client.models import PRIMITIVE_OPS, PRIMITIVE_SIGNATURES, Action, InvalidAction, TraceStep

PromptStyle = Literal["apivot", "text"]

VT_START = "<|vt_start|>"
VT_PAD = "<|vt_pad|>"
VT_END = "<|vt_end|>"
THINK_OPEN, THINK_CLOSE = "<think>", "</think>"
ANSWER_OPEN, ANSWER_CLOSE = "<answer>", "</answer>"

ARITY = {"open": 1, "pick": 1, "place": 4}
COORD_MIN, COORD_MAX = 0.0, 1000.0

VT_SPAN = re.compile(re.escape(VT_START) + r"(?:" + re.escape(VT_PAD) + r")*" + re.escape(VT_END))
STEP_MARK = re.compile(r"Step\s+(\d+)\s*:", re.IGNORECASE)
# The unfinished beginnings of a step marker at the end of a text ("S", "Ste", "Step 1", "Step 12 ").
_STEP_MARK_BEGUN = re.compile(r"S(?:t(?:e(?:p(?:\s+(?:\d+\s*)?)?)?)?)?\Z", re.IGNORECASE)
_ANSWER_LINE = re.compile(r"^[ \t*#]*answer[ \t*]*:[ \t*]*", re.IGNORECASE | re.MULTILINE)
_BULLET = re.compile(r"^(?:[-*\u2022]\s*|\d+\s*[.)]\s*)")
_CALL = re.compile(r"^(?P<op>[A-Za-z_]\w*)\s*\((?P<args>.*)\)\s*[;.,]?$", re.DOTALL)
_NUMBER = re.compile(r"^[+-]?(?:\d+(?:\.\d*)?|\.\d+)$")


def visual_thought_span(k: int) -> str:
    """The textual form of one visual thought: start, K pads, end."""
    return VT_START + VT_PAD * k + VT_END


def format_action(action: Action) -> str:
    """The canonical answer line of an action, e.g. ``place(bowl_1, minifridge_1, 512, 300)``."""
    return str(action)


def format_actions_for_prompt(ops: Sequence[str] = PRIMITIVE_OPS) -> str:
    """The prompt's {set_of_actions}: ``open(obj), pick(obj), place(obj, target, u, v)``."""
    return ", ".join(PRIMITIVE_SIGNATURES[op] for op in ops)


# ----------------------------------------------------------------------------------------------------------------
# Actions


def parse_action_line(
    line: str, objects: Iterable[str], allowed_ops: Sequence[str] = PRIMITIVE_OPS
) -> Action | InvalidAction:
    """Parse one answer line. Tolerant of spacing, quotes, case and list bullets; strict on arity, names and range."""
    raw = line.strip()
    body = _BULLET.sub("", raw).strip().strip("`").strip()
    match = _CALL.match(body)
    if match is None:
        return InvalidAction(line=raw, reason="not an action: expected op(arguments)")
    op = match["op"].lower()
    if op not in ARITY:
        return InvalidAction(line=raw, reason=f"unknown action {match['op']!r}; known: {', '.join(ARITY)}")
    if op not in allowed_ops:
        return InvalidAction(line=raw, reason=f"action {op!r} is not allowed here; allowed: {', '.join(allowed_ops)}")
    args = [a.strip().strip("'\"`").strip() for a in match["args"].replace("[", " ").replace("]", " ").split(",")]
    if args == [""]:
        args = []
    if len(args) != ARITY[op]:
        return InvalidAction(
            line=raw, reason=f"{op} takes {ARITY[op]} argument(s) as {PRIMITIVE_SIGNATURES[op]}, got {len(args)}"
        )
    by_lower = {name.lower(): name for name in objects}
    names = []
    for arg in args[: 2 if op == "place" else 1]:
        canonical = by_lower.get(arg.lower())
        if canonical is None:
            return InvalidAction(line=raw, reason=f"unknown object {arg!r}: not in the scene's object list")
        names.append(canonical)
    if op != "place":
        return Action(op=op, object=names[0])
    if names[0] == names[1]:
        return InvalidAction(line=raw, reason=f"cannot place {names[0]} on or in itself")
    point = []
    for axis, text in zip("uv", args[2:]):
        if not _NUMBER.match(text):
            return InvalidAction(line=raw, reason=f"{axis} must be a number in [0, 1000], got {text!r}")
        value = float(text)
        if not COORD_MIN <= value <= COORD_MAX:
            return InvalidAction(line=raw, reason=f"{axis} out of range [0, 1000]: {text}")
        point.append(value)
    return Action(op="place", object=names[0], target=names[1], point=(point[0], point[1]))


def parse_answer(
    answer: str, objects: Iterable[str], allowed_ops: Sequence[str] = PRIMITIVE_OPS
) -> tuple[list[Action], list[InvalidAction]]:
    """Parse every non-empty line of an answer section, keeping the failures with their reasons."""
    objects = list(objects)
    actions: list[Action] = []
    invalid: list[InvalidAction] = []
    for line in answer.splitlines():
        if not line.strip():
            continue
        parsed = parse_action_line(line, objects, allowed_ops)
        (actions if isinstance(parsed, Action) else invalid).append(parsed)
    return actions, invalid


# ----------------------------------------------------------------------------------------------------------------
# Traces


@dataclass
class ParsedOutput:
    """A planner's output, taken apart."""

    reasoning: str
    answer: str | None
    steps: list[TraceStep] = field(default_factory=list)
    actions: list[Action] = field(default_factory=list)
    invalid_actions: list[InvalidAction] = field(default_factory=list)
    visual_thoughts: int = 0


def parse_steps(reasoning: str) -> list[TraceStep]:
    """Split reasoning into ``Step k:`` steps; each step's text has its visual-thought spans removed."""
    marks = list(STEP_MARK.finditer(reasoning))
    steps = []
    for i, mark in enumerate(marks):
        end = marks[i + 1].start() if i + 1 < len(marks) else len(reasoning)
        chunk = reasoning[mark.end() : end]
        has_vt = VT_SPAN.search(chunk) is not None
        text = " ".join(VT_SPAN.sub(" ", chunk).split())
        steps.append(TraceStep(index=i + 1, text=text, visual_thought=has_vt))
    return steps


def split_output(text: str, style: PromptStyle) -> tuple[str, str | None]:
    """Return (reasoning, answer) for a raw output; answer is None when the output has no answer section."""
    if style == "apivot":
        start = text.find(THINK_OPEN)
        think_from = start + len(THINK_OPEN) if start >= 0 else 0
        close = text.find(THINK_CLOSE, think_from)
        answer_at = text.find(ANSWER_OPEN, think_from)
        think_to = close if close >= 0 else (answer_at if answer_at >= 0 else len(text))
        reasoning = text[think_from:think_to]
        if answer_at < 0:
            return reasoning, None
        body = text[answer_at + len(ANSWER_OPEN) :]
        end = body.find(ANSWER_CLOSE)
        return reasoning, body if end < 0 else body[:end]
    marks = list(_ANSWER_LINE.finditer(text))
    if not marks:
        return text, None
    last = marks[-1]
    return text[: last.start()], text[last.end() :]


def parse_output(
    text: str,
    objects: Iterable[str],
    *,
    style: PromptStyle = "apivot",
    allowed_ops: Sequence[str] = PRIMITIVE_OPS,
) -> ParsedOutput:
    """Parse a full planner output into steps, validated actions and invalid answer lines."""
    reasoning, answer = split_output(text, style)
    out = ParsedOutput(
        reasoning=reasoning,
        answer=answer,
        steps=parse_steps(reasoning),
        visual_thoughts=len(VT_SPAN.findall(reasoning)),
    )
    if answer is None:
        expected = "<answer> section" if style == "apivot" else "'Answer:' line"
        out.invalid_actions = [InvalidAction(line="", reason=f"no {expected} in the output")]
        return out
    out.actions, out.invalid_actions = parse_answer(answer, objects, allowed_ops)
    return out


@dataclass(frozen=True)
class ReferenceStep:
    """One step of a reference trace: its sentences, and whether a visual thought follows them."""

    text: str
    visual_thought: bool


def render_trace(steps: Sequence[ReferenceStep], plan: Sequence[Action], *, style: PromptStyle, k: int = 16) -> str:
    """Write a reference output exactly as a planner of that style is trained to produce it."""
    lines = "\n".join(format_action(a) for a in plan)
    if style == "apivot":
        parts = []
        for i, step in enumerate(steps, start=1):
            part = f"Step {i}: {step.text.strip()}"
            if step.visual_thought:
                part += " " + visual_thought_span(k)
            parts.append(part)
        return f"{THINK_OPEN}{' '.join(parts)}{THINK_CLOSE}{ANSWER_OPEN}\n{lines}\n{ANSWER_CLOSE}"
    reasoning = "\n".join(f"Step {i}: {step.text.strip()}" for i, step in enumerate(steps, start=1))
    return f"{reasoning}\nAnswer:\n{lines}"


def settled_length(text: str) -> int:
    """How much of a trace being decoded is final: all of it but a step marker it may still be writing. The
    runtime takes text back only over a step marker (mode ``always``, planner.decoding), so a stream that cannot
    take text back (OpenAI's chunks) sends up to here."""
    begun = _STEP_MARK_BEGUN.search(text)
    return begun.start() if begun else len(text)
