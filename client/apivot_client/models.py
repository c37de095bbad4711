"""Wire models of the APIVOT /plan contract.

These pydantic models are the contract itself: the server validates requests and serialises responses with them,
and the client builds requests and parses responses with them. Requests reject unknown fields (a typo in a field
name is an error, not a silently ignored option); responses ignore unknown fields so that an older client keeps
working against a newer server.

Request fields are strictly typed: an integer field takes only a JSON integer (``2.0`` and ``true`` are errors), a
boolean only ``true``/``false``, a number an integer or a float (never a string or a boolean).
"""

from __future__ import annotations

from typing import Annotated, Literal, Optional

from pydantic import BaseModel, ConfigDict, Field, Strict, StringConstraints, ValidationInfo, field_validator

SCHEMA_VERSION = "1"

# The primitive action set of the seed (appendix C.1). Keeping the names here lets every planner, the harness and
# the parser agree on them.
PRIMITIVE_OPS: tuple[str, ...] = ("open", "pick", "place")
PRIMITIVE_SIGNATURES: dict[str, str] = {
    "open": "open(obj)",
    "pick": "pick(obj)",
    "place": "place(obj, target, u, v)",
}

# Object names are `<category>_<id>` (the prompts say so); letters, digits and underscores.
ObjectName = Annotated[str, StringConstraints(pattern=r"^[A-Za-z][A-Za-z0-9_]*$", min_length=1, max_length=64)]
Op = Literal["open", "pick", "place"]
Mode = Literal["adaptive", "always", "never", "oracle"]
MAX_ORACLE_IMAGES = 32
# Strict scalars of the request models (lax pydantic would read "n_arms": 2.0 as 2 and "step": false as 0).
StrictInt = Annotated[int, Strict()]
StrictFloat = Annotated[float, Strict()]  # an int is still a number
StrictBool = Annotated[bool, Strict()]
Coordinate = Annotated[StrictFloat, Field(ge=0, le=1000)]


class _Request(BaseModel):
    model_config = ConfigDict(extra="forbid")


class _Response(BaseModel):
    model_config = ConfigDict(extra="ignore")


class SceneObject(_Request):
    """A detected object and the image position of its centre, normalised to 0-1000 on both axes."""

    name: ObjectName
    point: tuple[Coordinate, Coordinate]


class PlanRequest(_Request):
    """One planner call: the current observation of an episode and the goal."""

    planner: Optional[str] = Field(None, max_length=128, description="Hosted planner name; default: the first loaded.")
    goal: str = Field(..., min_length=1, max_length=4000)
    image: str = Field(..., min_length=1, description="Base64 PNG or JPEG (a data: URL prefix is accepted).")
    objects: list[SceneObject] = Field(..., min_length=1, max_length=256)
    constraints: list[Annotated[str, StringConstraints(min_length=1, max_length=500)]] = Field(
        default_factory=list, max_length=256, description="Symbolic facts, one sentence each (see the harness docs)."
    )
    n_arms: StrictInt = Field(1, ge=1, le=4)
    actions: Optional[list[Op]] = Field(
        None, min_length=1, max_length=3, description="Override of the primitive set offered to the planner."
    )
    mode: Mode = "adaptive"
    max_new_tokens: StrictInt = Field(1024, ge=1, le=8192)
    max_reasoning_tokens: Optional[StrictInt] = Field(None, ge=1, le=8192)
    temperature: StrictFloat = Field(
        0.0, ge=0.0, le=2.0, description="0: greedy. Any value > 0 is safe; a tiny one samples the argmax (greedy)."
    )
    top_p: StrictFloat = Field(1.0, gt=0.0, le=1.0, description="The nucleus always keeps the most likely token.")
    seed: Optional[StrictInt] = Field(None, ge=0, le=2**63 - 1)
    request_id: Optional[str] = Field(None, min_length=1, max_length=128, pattern=r"^[A-Za-z0-9._:\-]+$")
    episode_id: Optional[str] = Field(None, min_length=1, max_length=128)
    step: Optional[StrictInt] = Field(None, ge=0, le=1_000_000)
    return_latents: StrictBool = False
    stream: StrictBool = Field(
        False,
        description="Answer as server-sent events (text/event-stream): `trace` deltas and a `visual_thought` marker "
        "per thought while the planner decodes, then `plan` (the response object) or `error`.",
    )
    oracle_images: Optional[list[Annotated[str, StringConstraints(min_length=1)]]] = Field(
        None,
        min_length=1,
        max_length=MAX_ORACLE_IMAGES,
        validate_default=True,
        description="Mode oracle only: base64 PNG/JPEG future images; the i-th visual thought's pads take the "
        "planner's own encoding of the i-th (a privileged, ground-truth visual thought).",
    )

    @field_validator("oracle_images")
    @classmethod
    def _oracle_images_with_oracle_mode(cls, images: Optional[list[str]], info: ValidationInfo) -> Optional[list[str]]:
        mode = info.data.get("mode")
        if mode == "oracle" and not images:
            raise ValueError("mode 'oracle' needs at least one future image")
        if mode != "oracle" and images:
            raise ValueError("only mode 'oracle' takes future images")
        return images

    @field_validator("objects")
    @classmethod
    def _unique_names(cls, objects: list[SceneObject]) -> list[SceneObject]:
        seen: set[str] = set()
        for obj in objects:
            key = obj.name.lower()
            if key in seen:
                raise ValueError(f"duplicate object name {obj.name!r}")
            seen.add(key)
        return objects

    @field_validator("actions")
    @classmethod
    def _unique_ops(cls, ops: Optional[list[str]]) -> Optional[list[str]]:
        if ops is not None and len(set(ops)) != len(ops):
            raise ValueError("actions must not repeat a primitive")
        return ops


class Action(_Response):
    """A parsed, validated primitive: open(obj) | pick(obj) | place(obj, target, u, v)."""

    op: Op
    object: str
    target: Optional[str] = None
    point: Optional[tuple[float, float]] = None

    def __str__(self) -> str:
        if self.op == "place":
            u, v = (f"{c:g}" for c in self.point)  # type: ignore[union-attr]
            return f"place({self.object}, {self.target}, {u}, {v})"
        return f"{self.op}({self.object})"


class InvalidAction(_Response):
    """An answer line that did not parse or validate, with the reason. Never dropped silently."""

    line: str
    reason: str


class TraceStep(_Response):
    """One `Step k:` of the reasoning trace, its text with visual-thought spans removed."""

    index: int
    text: str
    visual_thought: bool


class Usage(_Response):
    prompt_tokens: int = 0
    image_tokens: int = 0
    reasoning_tokens: int = 0  # everything generated up to and including </think> (visual-thought tokens included)
    visual_thought_tokens: int = 0  # (K + 2) per visual thought
    visual_thoughts: int = 0
    oracle_visual_thoughts: int = 0  # mode oracle: thoughts whose pads took a ground-truth latent (the rest generated)
    answer_tokens: int = 0
    completion_tokens: int = 0  # reasoning_tokens + answer_tokens


class Timing(_Response):
    queue_ms: float = 0.0
    preprocess_ms: float = 0.0
    prefill_ms: float = 0.0
    decode_ms: float = 0.0
    total_ms: float = 0.0


class CheckpointIdentity(_Response):
    name: str
    hash: str


class Latent(_Response):
    """The latent visual state H (K x d) of one visual thought, little-endian float32, base64."""

    step: Optional[int] = None
    shape: tuple[int, int]
    dtype: Literal["float32"] = "float32"
    data: str


class PlanResponse(_Response):
    schema_version: str = SCHEMA_VERSION
    id: str
    planner: str
    checkpoint: CheckpointIdentity
    mode: Mode
    seed: Optional[int] = None
    trace: str
    steps: list[TraceStep]
    actions: list[Action]
    invalid_actions: list[InvalidAction]
    finish_reason: Literal["stop", "length"]
    usage: Usage
    timing: Timing
    latents: Optional[list[Latent]] = None


class PlannerInfo(_Response):
    name: str
    kind: str  # "model" | "fast_downward" | "random"
    checkpoint: str
    base_model: Optional[str] = None
    adapter: Optional[str] = None
    num_latent_tokens: Optional[int] = None
    prompt_style: Optional[str] = None
    prompt_template: Optional[str] = None  # "seed" (the seed's wording) or "compact"
    hash: str


class PlannersResponse(_Response):
    planners: list[PlannerInfo]
    default: str


class ReadyResponse(_Response):
    ready: bool
    planners: list[str]
    # Calls admitted per planner (queued or running): what a load balancer, or the harness over several endpoints,
    # routes by. Empty from a server that predates it.
    in_flight: dict[str, int] = {}


class ErrorDetail(_Response):
    code: str
    message: str
    field: Optional[str] = None


class ErrorBody(_Response):
    error: ErrorDetail


# -- the events of a streamed /plan (`"stream": true`) ------------------------------------------------------------


class TraceDelta(_Response):
    """Event ``trace``: from char ``offset`` on, the trace now reads ``text``. An offset before the end of the trace
    received so far means the planner took text back (mode ``always`` rewinding over a step marker to give the
    step its visual thought): keep ``trace[:offset] + text``. Only a step marker still being written is ever taken
    back, so the trace before ``settled`` is final (what a display, or an append-only stream, can show)."""

    offset: int
    text: str
    settled: int  # the trace before this char is final: what a later event may take back starts at or after it


class VisualThoughtEvent(_Response):
    """Event ``visual_thought``: the i-th visual thought was decoded; it starts at char ``offset`` of the trace."""

    index: int
    step: Optional[int] = None
    forced: bool = False  # inserted by the runtime (modes always and oracle), not sampled
    oracle: bool = False  # its pads took a ground-truth latent
    offset: int


class StreamError(_Response):
    """Event ``error``: the call failed after its stream began; ``status`` is the HTTP status it would have had."""

    status: int
    error: ErrorDetail
