"""What a dataset folder holds, line by line.

``demonstrations.jsonl`` is the simulated part: one line per instance index, a replayed expert demonstration with
its annotated subgoals and the observation after every action (or why the instance was skipped). ``examples.jsonl``
is one modality variant of it: one line per training example, derived without touching the simulator again.
"""

from __future__ import annotations

from typing import Literal, Optional, Union

from pydantic import BaseModel, ConfigDict, Field

from apivot_client.models import SceneObject

from .skeleton import ConstraintType, Placement, PlacementMetrics, Purpose, Subgoal, SubgoalKind

Modality = Literal["text", "visual_thought"]


class _Record(BaseModel):
    model_config = ConfigDict(extra="forbid")


class StateRecord(_Record):
    """The observation after ``t`` actions of the demonstration."""

    t: int
    image: str  # relative to the dataset folder
    objects: list[SceneObject]
    constraints: list[str]


class DemonstrationRecord(_Record):
    status: Literal["ok"] = "ok"
    index: int  # instance index in the suite (a relabelled record: its number in the folder, see ``instance``)
    suite: str
    seed: int
    # The suite instance the plan starts from, when it is not ``index``: a state a planner reached in the closed loop,
    # relabelled by the expert (``datagen relabel``), whose plan is the planner's executed actions then the expert's.
    instance: Optional[int] = None
    family: str
    goal: str
    n_arms: int
    occupancy_ratio: Optional[float]  # None for a hand-built instance, whose ratio is not measured
    n_prerequisites: int
    sorting_regime: Optional[str] = None
    plan: list[str]  # the expert's actions as answer lines, replayed to success
    subgoals: list[Subgoal]
    states: list[StateRecord]  # the rendered scenes: every start state and the state after each subgoal
    starts: list[int]  # the example start states t (0 alone when mid-episode examples are off)
    excluded_starts: int = 0  # start states left out because their remaining plan names an object not observed


class SkippedRecord(_Record):
    status: Literal["skipped"] = "skipped"
    index: int
    suite: str
    seed: int
    reason: str


DemonstrationLine = Union[DemonstrationRecord, SkippedRecord]


class ExampleStep(_Record):
    """One reasoning step of an example's trace; its visual thought (if any) is aligned to ``future_image``."""

    subgoal: SubgoalKind
    placement: Optional[Placement] = None
    purpose: Purpose
    constraint_type: ConstraintType
    tightness: float
    modality: Modality
    future_image: str  # the observation once this subgoal is achieved
    object: str
    target: Optional[str] = None
    actions: list[str]  # this step's answer lines (a held object's step has only its place)
    metrics: Optional[PlacementMetrics] = None


class ExampleRecord(_Record):
    id: str
    suite: str
    seed: int
    index: int  # the demonstration (the instance, unless ``instance`` says otherwise)
    instance: Optional[int] = None  # the demonstration's ``instance``
    t: int  # actions of the demonstration already executed at the example's start
    family: str
    goal: str
    objects: list[SceneObject]
    constraints: list[str]
    n_arms: int
    image: str  # the observation the planner is given
    style: Literal["apivot", "text"]
    k: int = Field(..., description="pad tokens per visual thought")
    trace: str
    plan: list[str]
    steps: list[ExampleStep]
    occupancy_ratio: Optional[float]
    n_prerequisites: int
    sorting_regime: Optional[str] = None


def example_features():
    """The ``datasets.Features`` of examples.jsonl, so files of different families load together (a column that is
    null throughout one file, such as containment's ``sorting_regime``, would otherwise be typed differently)::

        datasets.load_dataset("json", data_files=[...], features=example_features(), split="train")
    """
    from datasets import Features, List, Value

    text, real, integer = Value("string"), Value("float64"), Value("int64")
    metrics = {
        "target": text,
        "target_free_area_before": real,
        "object_footprint": real,
        "target_free_area_after": real,
        "remaining_goal_footprint": real,
        "cleared_region": text,
        "cleared_region_free_area_before": real,
        "cleared_region_remaining_goal_footprint": real,
    }
    step = {
        "subgoal": text, "placement": text, "purpose": text, "constraint_type": text, "tightness": real,
        "modality": text, "future_image": text, "object": text, "target": text, "actions": List(text),
        "metrics": metrics,
    }
    return Features({
        "id": text, "suite": text, "seed": integer, "index": integer, "instance": integer, "t": integer,
        "family": text, "goal": text,
        "objects": List({"name": text, "point": List(real)}), "constraints": List(text), "n_arms": integer,
        "image": text, "style": text, "k": integer, "trace": text, "plan": List(text), "steps": List(step),
        "occupancy_ratio": real, "n_prerequisites": integer, "sorting_regime": text,
    })


__all__ = [
    "example_features",
    "DemonstrationLine",
    "DemonstrationRecord",
    "ExampleRecord",
    "ExampleStep",
    "Modality",
    "PlacementMetrics",
    "SkippedRecord",
    "StateRecord",
    "Subgoal",
]
