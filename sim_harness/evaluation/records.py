"""The records of a run folder, one pydantic model per line kind.

`steps.jsonl` holds one StepRecord per planner call, `episodes.jsonl` one EpisodeRecord per finished episode and
`manifest.json` the run's Manifest. Readers ignore unknown fields so that newer runs stay readable by older reports.
"""

from __future__ import annotations

from typing import Any, Literal, Optional

from pydantic import BaseModel, ConfigDict, Field

from apivot_client.models import InvalidAction, TraceStep, Usage

RUN_SCHEMA = "apivot-run/1"

# Why an episode ended without success. ``unsettled``: the goal held but did not survive settling;
# ``repeated_failure``: the planner was about to get a request it had answered with a failed step;
# ``server_unavailable``: written by older runs only (an unreachable endpoint now stops the run).
FailureReason = Literal["max_steps", "wall_time", "unsettled", "repeated_failure", "server_unavailable"]


class _Record(BaseModel):
    model_config = ConfigDict(extra="ignore")


class StepResultRecord(_Record):
    ok: bool
    reason: Optional[str] = None


class StepRecord(_Record):
    """One planner call of an episode and what the harness did with its answer."""

    episode: int  # episode index within the run
    episode_id: str
    step: int  # 0-based loop iteration; one planner call each
    request_id: Optional[str] = None  # what the harness sent
    response_id: Optional[str] = None  # what the planner answered (the server's id)
    planner: Optional[str] = None
    returned_actions: list[str] = Field(default_factory=list)
    invalid_actions: list[InvalidAction] = Field(default_factory=list)
    executed_action: Optional[str] = None  # the first returned action; None when there was none to execute
    result: Optional[StepResultRecord] = None  # the simulator's verdict on the executed action
    failure: Optional[str] = None  # why this step failed (no valid action, planner error, action failed)
    finish_reason: Optional[str] = None
    trace: str = ""
    trace_steps: list[TraceStep] = Field(default_factory=list)
    usage: Usage = Field(default_factory=Usage)
    timing: dict[str, float] = Field(default_factory=dict)  # the planner's own timing (server side)
    latency_ms: float = 0.0  # harness-side wall time of the call, retries included
    server_errors: int = 0  # failed attempts that were retried
    success_after: bool = False  # the task's success predicate after this step


class EpisodeRecord(_Record):
    """One finished episode: its outcome, its costs and the instance's difficulty descriptors."""

    index: int
    episode_id: str
    suite: str
    family: str
    split: str
    seed: int  # the run seed; the instance is a function of (suite, index, seed)
    planner_seed: int  # base of the per-call seeds sent to the planner
    success: bool
    steps: int  # loop iterations (planner calls that were answered or failed)
    planner_calls: int
    failed_steps: int
    invalid_responses: int  # calls whose answer held no valid action
    failure_reason: Optional[FailureReason] = None
    last_failure: Optional[str] = None  # the last step failure, for a person reading the log
    max_steps: int
    expert_plan_length: Optional[int] = None
    completion_tokens: int = 0
    reasoning_tokens: int = 0
    visual_thought_tokens: int = 0
    visual_thoughts: int = 0
    trace_steps: int = 0
    trace_steps_with_visual_thought: int = 0
    server_errors: int = 0
    planner_ms: float = 0.0
    wall_s: float = 0.0
    occupancy_ratio: Optional[float] = None
    n_prerequisites: Optional[int] = None
    sorting_regime: Optional[str] = None
    n_arms: Optional[int] = None
    n_goal_objects: Optional[int] = None  # the objects the goal moves (bowls to store, food to sort)
    # Each executed place's outcome, in order (None: a run recorded before this field; the report reads its steps).
    places: Optional[list[bool]] = None


class Manifest(_Record):
    schema_: str = Field(RUN_SCHEMA, alias="schema")
    kind: str  # the harness-side planner kind: "endpoint", "expert", ...
    label: str  # the row name in reports
    config: dict[str, Any]
    git: dict[str, Any] = Field(default_factory=dict)
    planner_info: dict[str, Any] = Field(default_factory=dict)  # e.g. the server's /planners and /version
    created: str
    updated: str

    model_config = ConfigDict(extra="ignore", populate_by_name=True)
