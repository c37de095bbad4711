"""The constraint type of a reasoning-trace step, read from the step's own words (for seed Fig. 7).

The seed asks the planner to name each step's key constraint ("The key constraint is ..."), and it reports how
often the planner identifies each type and, of those steps, how often it emits a visual thought. The harness does
the same from the trace text of every step of every planner call: the sentence that names the key constraint when
there is one, else the whole step, matched against the phrase families below (first match wins). The types are
the datasets' (issue 4): symbolic precondition, current geometric, future geometric feasibility, unconstrained.
Classification happens when a report is written, from the step text kept in steps.jsonl, so it can be refined
without re-running an evaluation.
"""

from __future__ import annotations

import re

CONSTRAINT_TYPES = ("unconstrained", "symbolic_precondition", "current_geometric", "future_geometric_feasibility")
UNCLASSIFIED = "unclassified"

LABELS = {
    "unconstrained": "unconstrained",
    "symbolic_precondition": "symbolic precondition",
    "current_geometric": "limited free space",
    "future_geometric_feasibility": "downstream feasibility",
    UNCLASSIFIED: "unclassified",
}

_KEY_SENTENCE = re.compile(r"[^.;]*\b(?:key|main|most important|binding)\s+constraint\b[^.;]*", re.IGNORECASE)

# Order matters: "no constraint" before anything that mentions space; the future before the present.
_RULES: tuple[tuple[str, re.Pattern[str]], ...] = (
    ("unconstrained", re.compile(
        r"\b(?:unconstrained|no (?:real |particular |special |key |binding )?constraints?|constraint is none|"
        r"none\b|nothing (?:constrains|blocks)|(?:plenty|ample) of (?:free )?(?:space|room))", re.IGNORECASE)),
    ("future_geometric_feasibility", re.compile(
        r"\b(?:future|downstream|later|remaining|still to (?:come|be placed)|yet to be placed|subsequent|"
        r"(?:leave|leaves|leaving|keep|keeps|preserv\w*) (?:enough |sufficient )?(?:free )?(?:room|space)|"
        r"objects? to come|rest of the (?:goal )?objects)", re.IGNORECASE)),
    ("current_geometric", re.compile(
        r"\b(?:free (?:space|area)|space|room|fits?|fitting|capacity|collision|collid\w*|tight\w*|clearance|"
        r"margin|overlap\w*|footprint|crowded|cluttered)\b", re.IGNORECASE)),
    ("symbolic_precondition", re.compile(
        r"\b(?:precondition|door|closed|open(?:ed|ing)?|hands?|held|holding|accessib\w*|reachab\w*|obstacle|"
        r"block\w*|clear\w*|ordering|order|dependenc\w*|before|first|prerequisite)\b", re.IGNORECASE)),
)


def constraint_type(step_text: str) -> str:
    """One of CONSTRAINT_TYPES, or UNCLASSIFIED when the step names none of them."""
    key = _KEY_SENTENCE.search(step_text)
    for text in ((key.group(0),) if key else ()) + (step_text,):
        for kind, pattern in _RULES:
            if pattern.search(text):
                return kind
    return UNCLASSIFIED
