"""The place probe: where does the checkpoint put the object it holds, read digit by digit?

The closed loop's failing step is a place (docs/training.md): the object is named right and the point misses, on a
neighbour, a rim or outside the container. Decoding says only that it missed; this reads the point teacher-forced,
one forward pass per example whose answer starts with a place: at each digit of the reference ``u, v`` the model's
most likely digit, the rest of the number given. Tokenizers of this project write a number one digit a token.

- ``lead_top1``: the share whose leading digits of u and v are both right (the 100-unit cell of the image: which
  container, which side of it); ``u_lead_top1`` and ``v_lead_top1`` apart;
- ``error_median``: the median distance (units, 0-1000) from the reference point to the point its argmax digits spell;
  ``within_margin``: the share within ``MARGIN`` of it, the room on every side that datagen's reference spots have
  (``sim_harness.datagen.clearance``), so a point that near lands where the reference does;
- ``off_target``: the share whose spelled point is farther than ``REACH`` from the target's listed point, where no
  reference spot is (the wrong container, or the wrong side of the scene);
- ``copy_error_median`` / ``copy_within_margin``: the same for the target's listed point in the object list, what a
  planner that copies the coordinates scores, and ``copy_lead_top1`` its leading digits.

    python -m training placing --checkpoint runs/exp/d1 --data data/dev/containment-id --limit 120
"""

from __future__ import annotations

import json
import math
import re
import statistics
from dataclasses import asdict, dataclass
from typing import Optional, Sequence

import torch

from sim_harness.datagen.clearance import ClearanceSearch

from .collator import END_OF_TURN, Collator, answer_offset, model_inputs

_REFERENCE_SPOTS = ClearanceSearch()  # how datagen chose the reference places the probe reads against
MARGIN = _REFERENCE_SPOTS.enough  # units: the room a reference spot has on every side
REACH = _REFERENCE_SPOTS.radius  # units: how far from the target's listed point a reference spot can be
FIRST_ACTION = re.compile(r"\b(open|pick|place)\(")
PLACE = re.compile(r"place\(\s*(\w+)\s*,\s*(\w+)\s*,\s*(\d+)\s*,\s*(\d+)\s*\)")
DIGITS = "0123456789"


@dataclass
class PlacingReport:
    checkpoint: str
    examples: int
    lead_top1: float
    u_lead_top1: float
    v_lead_top1: float
    error_median: float
    within_margin: float
    off_target: float
    copy_lead_top1: float
    copy_error_median: float
    copy_within_margin: float

    def to_json(self) -> str:
        return json.dumps(asdict(self))


@dataclass(frozen=True)
class PlaceSpan:
    """The answer's first action when it is a place: its target and the character spans of its u and v digits."""

    target: str
    u: tuple[int, int]
    v: tuple[int, int]


def first_place(trace: str, answer_at: int) -> Optional[PlaceSpan]:
    """The answer's first action (from ``answer_at``, where ``<answer>`` or ``Answer:`` begins) when it is a place
    with a point, else None."""
    first = FIRST_ACTION.search(trace, answer_at) if answer_at >= 0 else None
    match = PLACE.match(trace, first.start()) if first is not None else None
    if match is None:
        return None
    return PlaceSpan(target=match.group(2), u=match.span(3), v=match.span(4))


def digit_positions(offsets: Sequence[tuple[int, int]], span: tuple[int, int]) -> list[int]:
    """Token indices of the characters of ``span``, one token a digit; ValueError when a token holds several."""
    positions = []
    for char in range(*span):
        hits = [i for i, (start, end) in enumerate(offsets) if start <= char < end]
        if len(hits) != 1 or offsets[hits[0]] != (char, char + 1):
            raise ValueError("the tokenizer merges the digits of a number; the probe reads one digit a token")
        positions.append(hits[0])
    return positions


def leading_digit_agrees(a: float, b: float) -> bool:
    """Whether two coordinates fall in the same 100-unit cell (the leading digit of a 3-digit number)."""
    return int(a) // 100 == int(b) // 100


def same_cell(a: Sequence[float], b: Sequence[float]) -> bool:
    """Whether two points fall in the same 100-unit cell on both axes."""
    return leading_digit_agrees(a[0], b[0]) and leading_digit_agrees(a[1], b[1])


def digit_token_ids(tokenizer, checkpoint: str) -> list[int]:
    """The token of each digit 0-9; ValueError when the tokenizer has no single-digit tokens."""
    ids = [tokenizer.convert_tokens_to_ids(d) for d in DIGITS]
    if any(i is None or i == tokenizer.unk_token_id for i in ids):
        raise ValueError(f"{checkpoint}: the tokenizer has no single-digit tokens; the probe reads one digit a token")
    return ids


def argmax_number(logits: torch.Tensor, positions: Sequence[int], digit_ids: Sequence[int]) -> int:
    """The number the most likely digit at each of ``positions`` spells, teacher-forced (logits: [L, V]; the token
    at position p is predicted at p - 1)."""
    best = logits[[p - 1 for p in positions]][:, digit_ids].argmax(dim=-1).tolist()  # [digits of the number]
    return int("".join(DIGITS[b] for b in best))


def place_digits(collator: Collator, example, encoded) -> Optional[tuple[PlaceSpan, list[list[int]]]]:
    """The reference answer's first place and the positions in ``encoded.input_ids`` of its u and v digits (one list
    each, in order); None when the answer does not begin with a place onto a listed object."""
    record = example.record
    place = first_place(record.trace, answer_offset(record.trace, collator.prompt_style))
    if place is None or place.target not in {o.name for o in record.objects}:
        return None
    offsets = collator.tokenizer(record.trace + END_OF_TURN, add_special_tokens=False,
                                 return_offsets_mapping=True)["offset_mapping"]
    return place, [[encoded.prompt_length + i for i in digit_positions(offsets, span)] for span in (place.u, place.v)]


@dataclass(frozen=True)
class PlaceReading:
    """One held state read: the point the argmax digits spell, the reference point, the target's listed point."""

    predicted: tuple[int, int]
    reference: tuple[int, int]
    listed: tuple[float, float]


def summarize(readings: Sequence[PlaceReading], *, checkpoint: str) -> PlacingReport:
    """The report over the readings (at least one)."""
    def share(flags) -> float:
        return sum(flags) / len(readings)

    errors = [math.dist(r.predicted, r.reference) for r in readings]
    copy_errors = [math.dist(r.listed, r.reference) for r in readings]
    return PlacingReport(
        checkpoint=checkpoint, examples=len(readings),
        lead_top1=share(same_cell(r.predicted, r.reference) for r in readings),
        u_lead_top1=share(leading_digit_agrees(r.predicted[0], r.reference[0]) for r in readings),
        v_lead_top1=share(leading_digit_agrees(r.predicted[1], r.reference[1]) for r in readings),
        error_median=statistics.median(errors), within_margin=share(e <= MARGIN for e in errors),
        off_target=share(math.dist(r.predicted, r.listed) > REACH for r in readings),
        copy_lead_top1=share(same_cell(r.listed, r.reference) for r in readings),
        copy_error_median=statistics.median(copy_errors), copy_within_margin=share(e <= MARGIN for e in copy_errors),
    )


@torch.inference_mode()
def placing(planner, examples: Sequence, *, checkpoint: str, progress: bool = True) -> PlacingReport:
    """The probe over the examples whose reference answer begins with a place."""
    from tqdm.auto import tqdm

    bundle = planner.bundle
    tokenizer = bundle.processor.tokenizer
    collator = Collator.of(bundle)
    digit_ids = digit_token_ids(tokenizer, checkpoint)
    readings = []
    for example in tqdm(examples, desc="placing", disable=not progress, dynamic_ncols=True):
        if example.is_perception:
            continue
        encoded = collator.encode(example)
        found = place_digits(collator, example, encoded)
        if found is None:
            continue
        place, positions = found
        logits = bundle.model(**model_inputs(collator.collate([encoded]))).logits[0]  # [L, V]
        predicted = [argmax_number(logits, at, digit_ids) for at in positions]
        listed = next(o.point for o in example.record.objects if o.name == place.target)
        reference = tuple(int(example.record.trace[a:b]) for a, b in (place.u, place.v))
        readings.append(PlaceReading(tuple(predicted), reference, (listed[0], listed[1])))
    if not readings:
        raise ValueError(f"{checkpoint}: no example's answer begins with a place; give mid-episode states with an "
                         "object held")
    return summarize(readings, checkpoint=checkpoint)
