"""A dataset's stats.json: counts by family and constraint type, visual-thought shares, plan lengths, token counts."""

from __future__ import annotations

import statistics
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any, Optional, Sequence

from planner.grammar import VT_END, VT_PAD, VT_START, visual_thought_span

from .records import ExampleRecord, ExampleStep
from .skeleton import CONSTRAINT_TYPES

REPO_ROOT = Path(__file__).resolve().parents[2]
DEFAULT_TOKENIZER_DIR = REPO_ROOT / "checkpoints" / "tiny-random"


class TokenCounter:
    """Counts a trace's tokens with the tiny checkpoint's tokenizer when it is there (offline, a local file), else
    whitespace tokens with each visual thought counted as its K + 2 tokens. ``name`` says which one counted."""

    def __init__(self, tokenizer_dir: Optional[Path] = None) -> None:
        folder = Path(tokenizer_dir) if tokenizer_dir is not None else DEFAULT_TOKENIZER_DIR
        files = sorted(folder.rglob("tokenizer.json")) if folder.is_dir() else []
        if tokenizer_dir is not None and not files:
            raise ValueError(f"{tokenizer_dir}: no tokenizer.json in this folder")
        self._tokenizer = None
        self.name = "whitespace (a visual thought counts as K + 2)"
        if files:
            from tokenizers import Tokenizer

            self._tokenizer = Tokenizer.from_file(str(files[0]))
            try:
                self.name = str(files[0].relative_to(REPO_ROOT))
            except ValueError:
                self.name = str(files[0])

    def count(self, text: str, k: int) -> int:
        if self._tokenizer is not None:
            return len(self._tokenizer.encode(text, add_special_tokens=False).ids)
        span = visual_thought_span(k)
        n_vt = text.count(span)
        plain = text.replace(span, " ")
        for tag in (VT_START, VT_PAD, VT_END):
            plain = plain.replace(tag, " ")
        return len(plain.split()) + n_vt * (k + 2)


def _summary(values: Sequence[float]) -> dict[str, float]:
    if not values:
        return {"mean": 0.0, "median": 0.0, "p95": 0.0, "min": 0.0, "max": 0.0}
    ordered = sorted(values)
    return {
        "mean": round(statistics.fmean(ordered), 3),
        "median": float(statistics.median(ordered)),
        "p95": float(ordered[min(len(ordered) - 1, int(0.95 * len(ordered)))]),
        "min": float(ordered[0]),
        "max": float(ordered[-1]),
    }


def _share(part: int, whole: int) -> float:
    return round(part / whole, 4) if whole else 0.0


def dataset_stats(
    examples: Sequence[ExampleRecord],
    *,
    tokens: TokenCounter,
    modality: dict[str, Any],
    expander: dict[str, Any],
    generation: dict[str, Any],
) -> dict[str, Any]:
    steps = [step for ex in examples for step in ex.steps]
    n_vt = sum(step.modality == "visual_thought" for step in steps)
    by_type: Counter[str] = Counter(step.constraint_type for step in steps)
    vt_by_type: Counter[str] = Counter(step.constraint_type for step in steps if step.modality == "visual_thought")
    tightness_by_type: dict[str, list[float]] = defaultdict(list)
    for step in steps:
        tightness_by_type[step.constraint_type].append(step.tightness)
    trace_tokens = [tokens.count(ex.trace, ex.k) for ex in examples]
    return {
        **generation,
        "n_examples": len(examples),
        "n_demonstrations": len({ex.index for ex in examples}),
        "n_steps": len(steps),
        "style": examples[0].style if examples else None,
        "k": examples[0].k if examples else None,
        "modality": {**modality, "share_reached": _share(n_vt, len(steps))},
        "visual_thought_share": _share(n_vt, len(steps)),
        "visual_thought_share_by_constraint_type": {t: _share(vt_by_type[t], by_type[t]) for t in CONSTRAINT_TYPES},
        "counts": {
            "examples_by_family": dict(sorted(Counter(ex.family for ex in examples).items())),
            "steps_by_constraint_type": {t: by_type[t] for t in CONSTRAINT_TYPES},
            "steps_by_purpose": dict(sorted(Counter(step.purpose for step in steps).items())),
            "steps_by_subgoal": dict(
                sorted(Counter(step.placement or step.subgoal for step in steps).items())
            ),
            "visual_thoughts_by_constraint_type": {t: vt_by_type[t] for t in CONSTRAINT_TYPES},
            "examples_mid_episode": sum(ex.t > 0 for ex in examples),
            "examples_starting_with_a_held_object": sum(any(_held(step) for step in ex.steps) for ex in examples),
        },
        "tightness_by_constraint_type": {t: _summary(tightness_by_type[t]) for t in CONSTRAINT_TYPES},
        "plan_length": {**_summary([len(ex.plan) for ex in examples]), "histogram": _histogram(len(ex.plan) for ex in examples)},
        "steps_per_example": _summary([len(ex.steps) for ex in examples]),
        "trace_tokens": {"counted_with": tokens.name, **_summary(trace_tokens), "total": sum(trace_tokens)},
        "expander": expander,
    }


def _held(step: ExampleStep) -> bool:
    """A place step whose pick happened before the example starts."""
    return step.subgoal == "place" and not step.actions[0].startswith("pick(")


def _histogram(values) -> dict[str, int]:
    return {str(k): v for k, v in sorted(Counter(values).items())}
