"""The seeing probe: does a base read where the scene's objects are off its image?

The tiny base plays the pretrained VLM that already points at objects (datagen/perception.py), and a visual thought
can only carry what its vision tower encodes. This reads that, teacher-forced, one forward pass per ``datagen
perception`` example: at each digit of each movable object's ``name: [x, y]`` line of the reference description, the
model's most likely digit, the name and the earlier digits given. The counter and the containers stand in the same
place scene after scene, so they are left out; a movable object's point is only in the image (the question names
nothing).

- ``objects``: the movable points read; ``error_median``: the median distance (units, 0-1000) from each to the point
  its argmax digits spell; ``within_margin``: the share within ``MARGIN`` (the room a reference place has on every
  side); ``lead_top1``: the share whose leading digits of x and y are both right (the 100-unit cell);
- ``blind_error_median`` / ``blind_within_margin`` / ``blind_lead_top1``: the same for the mean of the probe set's
  movable points, what a model that ignores the image but knows where objects tend to stand scores;
- ``several_of_kind``: the share of points whose kind has other movable objects in the scene (bowl_1 beside bowl_2:
  they differ by a random colour, so in the scene's order the image does not say which is which);
  ``kind_error_median`` / ``kind_within_margin`` (and ``blind_kind_*``): the distance to the nearest movable object
  of the point's kind instead, which the image does answer in any order.

    python -m training seeing --checkpoint checkpoints/tiny-base --data data/dev/containment-id-perception --limit 60
"""

from __future__ import annotations

import json
import math
import re
import statistics
from dataclasses import asdict, dataclass
from typing import Sequence

import torch

from sim_harness.datagen.perception import kind_of

from .collator import END_OF_TURN, Collator, model_inputs
from .placing import MARGIN, argmax_number, digit_positions, digit_token_ids, same_cell

POINT_LINE = re.compile(r"^(\w+): \[(\d+), (\d+)\]", re.M)
HOLDS_LINE = re.compile(r"^(\w+) holds: ", re.M)


@dataclass
class SeeingReport:
    checkpoint: str
    examples: int
    objects: int
    error_median: float
    within_margin: float
    lead_top1: float
    blind_error_median: float
    blind_within_margin: float
    blind_lead_top1: float
    several_of_kind: float
    kind_error_median: float
    kind_within_margin: float
    blind_kind_error_median: float
    blind_kind_within_margin: float

    def to_json(self) -> str:
        return json.dumps(asdict(self))


@dataclass(frozen=True)
class PointSpan:
    """A movable object's line of a description: its name and the character spans of its x and y digits."""

    name: str
    x: tuple[int, int]
    y: tuple[int, int]


def movable_points(answer: str) -> list[PointSpan]:
    """The description's point lines of objects that are neither a counter, nor a container with a door, nor one
    the description says holds something."""
    holders = set(HOLDS_LINE.findall(answer))
    spans = []
    for match in POINT_LINE.finditer(answer):
        rest = answer[match.end():].partition("\n")[0]
        name = match.group(1)
        if name.startswith("counter") or name in holders or "(door" in rest:
            continue
        spans.append(PointSpan(name=name, x=match.span(2), y=match.span(3)))
    return spans


@dataclass(frozen=True)
class PointReading:
    """One movable object read: the point its argmax digits spell, the reference point, and the reference points of
    every movable object of its kind in the scene (its own among them)."""

    predicted: tuple[int, int]
    reference: tuple[int, int]
    kind: tuple[tuple[int, int], ...] = ()

    @property
    def kind_points(self) -> tuple[tuple[int, int], ...]:
        return self.kind or (self.reference,)


def summarize(readings: Sequence[PointReading], *, checkpoint: str, examples: int) -> SeeingReport:
    """The report over the readings (at least one), the blind prediction being their references' mean."""
    mean = (statistics.fmean(r.reference[0] for r in readings), statistics.fmean(r.reference[1] for r in readings))

    def figures(points) -> tuple[float, float, float]:
        errors = [math.dist(p, r.reference) for p, r in zip(points, readings)]
        cells = [same_cell(p, r.reference) for p, r in zip(points, readings)]
        return statistics.median(errors), sum(e <= MARGIN for e in errors) / len(errors), sum(cells) / len(cells)

    def kind_figures(points) -> tuple[float, float]:
        errors = [min(math.dist(p, q) for q in r.kind_points) for p, r in zip(points, readings)]
        return statistics.median(errors), sum(e <= MARGIN for e in errors) / len(errors)

    predicted, blind_points = [r.predicted for r in readings], [mean] * len(readings)
    seen, blind = figures(predicted), figures(blind_points)
    seen_kind, blind_kind = kind_figures(predicted), kind_figures(blind_points)
    return SeeingReport(checkpoint=checkpoint, examples=examples, objects=len(readings),
                        error_median=seen[0], within_margin=seen[1], lead_top1=seen[2],
                        blind_error_median=blind[0], blind_within_margin=blind[1], blind_lead_top1=blind[2],
                        several_of_kind=sum(len(r.kind_points) > 1 for r in readings) / len(readings),
                        kind_error_median=seen_kind[0], kind_within_margin=seen_kind[1],
                        blind_kind_error_median=blind_kind[0], blind_kind_within_margin=blind_kind[1])


@torch.inference_mode()
def seeing(planner, examples: Sequence, *, checkpoint: str, progress: bool = True) -> SeeingReport:
    """The probe over the perception examples (other examples are skipped)."""
    from tqdm.auto import tqdm

    bundle = planner.bundle
    tokenizer = bundle.processor.tokenizer
    collator = Collator.of(bundle)
    digit_ids = digit_token_ids(tokenizer, checkpoint)
    readings, read_examples = [], 0
    for example in tqdm(examples, desc="seeing", disable=not progress, dynamic_ncols=True):
        if not example.is_perception:
            continue
        spans = movable_points(example.record.answer)
        if not spans:
            continue
        encoded = collator.encode(example)
        offsets = tokenizer(example.record.answer + END_OF_TURN, add_special_tokens=False,
                            return_offsets_mapping=True)["offset_mapping"]
        logits = bundle.model(**model_inputs(collator.collate([encoded]))).logits[0]  # [L, V]
        answer = example.record.answer
        points = {span.name: tuple(int(answer[a:b]) for a, b in (span.x, span.y)) for span in spans}
        for span in spans:
            x, y = (argmax_number(logits, [encoded.prompt_length + i for i in digit_positions(offsets, chars)],
                                  digit_ids) for chars in (span.x, span.y))
            kind = tuple(q for name, q in points.items() if kind_of(name) == kind_of(span.name))
            readings.append(PointReading(predicted=(x, y), reference=points[span.name], kind=kind))
        read_examples += 1
    if not readings:
        raise ValueError(f"{checkpoint}: no perception example describes a movable object; give a `datagen "
                         "perception` folder")
    return summarize(readings, checkpoint=checkpoint, examples=read_examples)
