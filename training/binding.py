"""The binding probe: does the checkpoint name the object its hand holds?

When the scene's facts say ``bowl_2 is held``, the reference trace's first object name is that object ("I am already
holding bowl_2, ..."), and the answer's place action names it again. Getting it right means finding, among the
scene's names, the one the facts bind to ``held``: a retrieval a transformer must learn (two heads composed across
layers), and the unit the closed loop fails on first (``X is not held``). Decoding tells it only after the whole
trace and through sampling noise; this reads it teacher-forced, one forward pass per example: at the position
before the trace's first object name, the scene's names ranked by the model's log-probability.

- ``held_top1``: the share of examples whose highest-ranked scene name is the held object;
- ``p_held``: the mean probability on the held object's token;
- ``chance``: the mean of 1 / (movable names in the scene), the score of a model that knows an object is named
  here but not which (movable: neither a counter nor a container the facts describe); ``chance_goal``: the same
  among the movable names the goal mentions (a model that knows it is one of the goal's objects).

    python -m training binding --checkpoint checkpoints/apivot-tiny --data data/dev/containment-id --limit 120
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import asdict, dataclass
from typing import Optional, Sequence

import torch

from .collator import Collator, model_inputs

HELD = " is held"


@dataclass
class BindingReport:
    checkpoint: str
    examples: int
    held_top1: float
    p_held: float
    chance: float
    chance_goal: float

    def to_json(self) -> str:
        return json.dumps(asdict(self))


def held_object(constraints: Sequence[str]) -> Optional[str]:
    """The object the facts say is held (the first, with two arms), or None when the hand is empty."""
    return next((c[: -len(HELD)] for c in constraints if c.endswith(HELD)), None)


def movable_names(names: Sequence[str], constraints: Sequence[str]) -> list[str]:
    """The scene's names less counters and the containers that facts say hold things or have a door."""
    fixed = {c.split()[0] for c in constraints if " door is " in c}
    fixed |= {c.split()[-1] for c in constraints if " is inside " in c or " is on " in c}
    return [n for n in names if n not in fixed and not n.startswith("counter")]


def goal_names(goal: str) -> set[str]:
    """The object names a goal sentence mentions (``<letters>_<digits>`` words)."""
    return set(re.findall(r"[A-Za-z]+_[0-9]+", goal))


def first_name_position(ids: Sequence[int], start: int, name_ids: dict[str, int]) -> Optional[int]:
    """The first position at or after ``start`` whose token is one of the scene's names (None if none is)."""
    wanted = set(name_ids.values())
    return next((i for i in range(start, len(ids)) if ids[i] in wanted), None)


def rank_names(log_probs: torch.Tensor, name_ids: dict[str, int]) -> list[str]:
    """The names ordered by the model's log-probability of their token, highest first (log_probs: [V])."""
    return sorted(name_ids, key=lambda n: float(log_probs[name_ids[n]]), reverse=True)


@torch.inference_mode()
def binding(planner, examples: Sequence, *, checkpoint: str, progress: bool = True) -> BindingReport:
    """The probe over the examples whose facts hold an object and whose names are each one token."""
    from tqdm.auto import tqdm

    bundle = planner.bundle
    tokenizer = bundle.processor.tokenizer
    collator = Collator.of(bundle)
    top1, p_held, chance, chance_goal = [], [], [], []
    for example in tqdm(examples, desc="binding", disable=not progress, dynamic_ncols=True):
        record = example.record
        held = None if example.is_perception else held_object(record.constraints)
        if held is None:
            continue
        names = [o.name for o in record.objects]
        tokens = {n: tokenizer(n, add_special_tokens=False)["input_ids"] for n in names}
        if any(len(t) != 1 for t in tokens.values()):
            raise ValueError(f"{checkpoint}: the tokenizer splits an object name of {record.id} into several "
                             "tokens; the probe reads one token per name")
        name_ids = {n: t[0] for n, t in tokens.items()}
        encoded = collator.encode(example)
        at = first_name_position(encoded.input_ids, encoded.prompt_length, name_ids)
        if at is None or encoded.input_ids[at] != name_ids[held]:
            raise ValueError(f"{record.id}: the reference trace's first object name is not the held {held}")
        logits = bundle.model(**model_inputs(collator.collate([encoded]))).logits[0, at - 1].float()  # [V]
        log_probs = torch.log_softmax(logits, dim=-1)
        top1.append(rank_names(log_probs, name_ids)[0] == held)
        p_held.append(math.exp(float(log_probs[name_ids[held]])))
        movable = movable_names(names, record.constraints)
        chance.append(1.0 / max(1, len(movable)))
        in_goal = goal_names(record.goal)
        chance_goal.append(1.0 / max(1, len([n for n in movable if n in in_goal])))
    if not top1:
        raise ValueError(f"{checkpoint}: none of the examples has an object held; give a dataset of mid-episode states")
    n = len(top1)
    return BindingReport(checkpoint=checkpoint, examples=n, held_top1=sum(top1) / n, p_held=sum(p_held) / n,
                         chance=sum(chance) / n, chance_goal=sum(chance_goal) / n)
