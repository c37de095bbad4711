"""Perception examples for building a base that sees: questions about a rendered scene, answered from the simulator.

The seed starts from Qwen3-VL-8B, which already points at objects and judges free space before any APIVOT training;
the tiny base plays that role, so it is pretrained on what such a model knows about these scenes, and never on the
reference traces (text-only SFT and the curriculum both learn to plan from the same base). One example per rendered
state of a dataset's demonstrations, its answer every fact of the scene the image shows:

    Q: Describe the scene: each object's center [x, y] (0-1000), what each container holds, and where the held
       object fits.
    A: counter_1: [494, 565]
       minifridge_1: [819, 531] (door open)
       ...
       minifridge_1 holds: jar_1, bowl_4
       bowl_1 fits inside minifridge_1 at [660, 483]

Points are the harness's own (the projected centre of each visible object); the fit is the demonstration's next
place point (widened, datagen/clearance.py) when an object is held. Derived from ``demonstrations.jsonl`` without
simulating again; the folder links the source's images.

Several objects of one kind (bowl_1, bowl_2, bowl_3) differ in the image only by a random colour, so nothing in it
says which is bowl_1: in the scene's order (``order="scene"``, the shipped recipe's) their points are a guess among
the kind's. ``order="left-to-right"`` lists the objects of each kind in the order of their x, the other lines where
they were, which the image does answer.
"""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path
from typing import Literal, Optional, get_args

from pydantic import BaseModel, ConfigDict

from apivot_client.models import SceneObject
from planner.grammar import parse_action_line

from .dataset import DEMONSTRATIONS, EXAMPLES, IMAGES, STATS, DatasetError, _link, make_folder, read_demonstrations
from .dataset import pieces_of, read_settings, write_atomic
from .records import DemonstrationRecord, StateRecord

QUESTION = (
    "Describe the scene: each object's center [x, y] (0-1000), what each container holds, and where the held "
    "object fits."
)

Order = Literal["scene", "left-to-right"]
ORDERS: tuple[str, ...] = get_args(Order)


def kind_of(name: str) -> str:
    """The object kind a harness name stands for: bowl for bowl_2."""
    return name.rpartition("_")[0] or name


def left_to_right(objects: list[SceneObject]) -> list[SceneObject]:
    """``objects`` with each kind's objects in the order of their x (then y), at the places the kind had."""
    by_kind = defaultdict(list)
    for obj in objects:
        by_kind[kind_of(obj.name)].append(obj)
    queues = {kind: iter(sorted(objs, key=lambda o: (o.point[0], o.point[1]))) for kind, objs in by_kind.items()}
    return [next(queues[kind_of(obj.name)]) for obj in objects]


class PerceptionRecord(BaseModel):
    """One image and its question and answer (a line of a perception folder's examples.jsonl)."""

    model_config = ConfigDict(extra="forbid")

    kind: Literal["perception"] = "perception"
    id: str
    image: str  # relative to the dataset folder
    question: str
    answer: str


def describe(state: StateRecord, next_action: Optional[str], order: Order = "scene") -> str:
    """The answer for one state: points (with door states, in ``order``), contents, and the held object's fit."""
    doors, contents, held = {}, defaultdict(list), []
    for fact in state.constraints:
        words = fact.split()
        if fact.endswith("door is open") or fact.endswith("door is closed"):
            doors[words[0]] = words[-1]
        elif " is inside " in fact:
            contents[words[-1]].append(words[0])
        elif fact.endswith(" is held"):
            held.append(words[0])
    lines = []
    for obj in (left_to_right(state.objects) if order == "left-to-right" else state.objects):
        door = f" (door {doors[obj.name]})" if obj.name in doors else ""
        lines.append(f"{obj.name}: [{round(obj.point[0])}, {round(obj.point[1])}]{door}")
    for container in sorted(contents):
        lines.append(f"{container} holds: {', '.join(contents[container])}")
    if held and next_action is not None and next_action.startswith("place("):
        action = parse_action_line(next_action, [o.name for o in state.objects])
        if getattr(action, "op", None) == "place" and action.object in held:
            u, v = action.point
            where = "on" if action.target.startswith("counter") else "inside"
            lines.append(f"{action.object} fits {where} {action.target} at [{round(u)}, {round(v)}]")
    return "\n".join(lines)


def perception_examples(demo: DemonstrationRecord, order: Order = "scene") -> list[PerceptionRecord]:
    out = []
    for state in demo.states:
        next_action = demo.plan[state.t] if state.t < len(demo.plan) else None
        out.append(PerceptionRecord(
            id=f"{demo.suite.replace('/', '-')}-s{demo.seed}-i{demo.index:05d}-t{state.t:02d}-perception",
            image=state.image,
            question=QUESTION,
            answer=describe(state, next_action, order),
        ))
    return out


def used_demonstrations(src: Path, n: int) -> list[DemonstrationRecord]:
    """The demonstrations the folder's first n examples come from: all of a generated folder's, and only the
    first scenes of a variant written with fewer examples (``variant --n``), whose demonstrations file is its
    source's."""
    demos = [d for d in read_demonstrations(src) if isinstance(d, DemonstrationRecord)]
    used = {piece.demo.index for piece in pieces_of(demos, n)}
    return [d for d in demos if d.index in used]


def write_perception(src: Path, out: Path, *, n: Optional[int] = None, order: Order = "scene") -> dict:
    """The perception examples of ``src``'s demonstrations (the first ``n``, points in ``order``) into ``out``
    (linking its images)."""
    if order not in ORDERS:
        raise DatasetError(f"order must be one of {', '.join(ORDERS)}, not {order!r}")
    src, out = Path(src), Path(out)
    settings = read_settings(src)
    demos = used_demonstrations(src, settings["n"])
    examples = [e for d in demos for e in perception_examples(d, order)]
    if n is not None:
        if n > len(examples):
            raise DatasetError(f"{src} gives {len(examples)} perception examples, fewer than the {n} asked for")
        examples = examples[:n]
    if not examples:
        raise DatasetError(f"{src}: no demonstrations to describe")
    make_folder(out)
    if src.resolve() != out.resolve():
        for name in (DEMONSTRATIONS, IMAGES):
            _link(out, src, name)
        write_atomic(out / "datagen.json", json.dumps({**settings, "n": len(examples), "source": str(src),
                                                         "kind": "perception", "order": order}, indent=2) + "\n")
    (out / STATS).unlink(missing_ok=True)
    write_atomic(out / EXAMPLES, "".join(e.model_dump_json() + "\n" for e in examples))
    stats = {"kind": "perception", "order": order, "n_examples": len(examples), "n_demonstrations": len(demos),
             "answer_lines_mean": round(sum(e.answer.count("\n") + 1 for e in examples) / len(examples), 2),
             "with_fit": sum("fits" in e.answer for e in examples)}
    write_atomic(out / STATS, json.dumps(stats, indent=2) + "\n")
    return stats
