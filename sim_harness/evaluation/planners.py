"""The harness-side planner interface, and the planners the evaluator can drive through it.

The closed loop talks to one small interface, EpisodePlanner: given the current observation of an episode, answer
with the contract's own PlanResponse (or say why there is none). Every planner — a /plan endpoint through the
client, the privileged in-process expert, and harness-side baselines — answers in that one form, so the loop, the
logs and the report treat them all alike.

Adding a harness-side planner is local: subclass EpisodePlanner, decorate it with ``@register_planner("name")``,
build it from a PlannerConfig in ``from_config``, and make sure its module is imported by PLANNER_MODULES below.
``python -m sim_harness eval --harness-planner name`` then runs it; planner-specific settings arrive through
``--option key=value`` in ``PlannerConfig.options``.
"""

from __future__ import annotations

import importlib
import time
import uuid
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Callable, ClassVar, Optional

from apivot_client.models import CheckpointIdentity, PlanResponse, Timing, Usage

if TYPE_CHECKING:  # the simulator is imported only where an episode actually runs
    from sim_harness.env import KitchenEnv
    from sim_harness.suites import TaskInstance


class PlannerConfigError(ValueError):
    """A harness-side planner that cannot be built from the given settings (unknown name, missing endpoint...)."""


class EndpointUnavailable(RuntimeError):
    """The planner's endpoint has been unreachable (or answering 5xx) for longer than the endpoint timeout: the
    run stops; its finished episodes are kept and ``--resume`` continues it."""


class Outage:
    """How long an endpoint has been failing without a break. Each failure returns how long to wait before the
    next attempt (exponential backoff, at least the server's Retry-After, never past the deadline); once the
    endpoint has failed for ``timeout_s`` it raises EndpointUnavailable. Any answer ends the outage."""

    def __init__(self, what: str, timeout_s: float, backoff_s: float):
        self.what, self.timeout_s, self.backoff_s = what, timeout_s, backoff_s
        self.since: Optional[float] = None
        self.failures = 0

    def failed(self, exc: BaseException, retry_after: Optional[float] = None) -> float:
        now = time.monotonic()
        if self.since is None:
            self.since, self.failures = now, 0
        down = now - self.since
        if down >= self.timeout_s:
            raise EndpointUnavailable(
                f"{self.what} has been unreachable or failing for {down:.0f} s (--endpoint-timeout-s "
                f"{self.timeout_s:g}); last error: {exc}"
            )
        delay = max(self.backoff_s * 2**self.failures, retry_after or 0.0)
        self.failures += 1
        return min(delay, 30.0, self.timeout_s - down)

    def answered(self) -> None:
        self.since, self.failures = None, 0


@dataclass(frozen=True)
class PlannerConfig:
    """Every setting a harness-side planner may need; picklable, so each worker process builds its own planner."""

    endpoints: tuple[str, ...] = ()  # base URLs of servers hosting the same planner (--endpoint, repeatable)
    planner: Optional[str] = None  # the hosted planner's name on the endpoint; None: the server's default
    api_key: Optional[str] = None
    mode: str = "adaptive"  # visual-thought mode: adaptive | always | never | oracle (privileged: future images)
    max_new_tokens: int = 1024
    temperature: float = 0.0
    request_timeout_s: float = 300.0
    endpoint_timeout_s: float = 120.0  # how long the endpoint may stay unreachable or 5xx before the run stops
    backoff_s: float = 0.5
    ready_timeout_s: float = 60.0  # how long to wait for a server that is still loading
    options: dict[str, str] = field(default_factory=dict)

    @property
    def endpoint(self) -> Optional[str]:
        """The one endpoint of a planner that takes one (the first given)."""
        return self.endpoints[0] if self.endpoints else None


@dataclass
class Episode:
    """What a planner may know of the episode it plans for. `env` is privileged: only the expert and privileged
    baselines (as the seed's VLM-TAMP refiner) may read the simulator through it."""

    index: int
    episode_id: str
    suite: str
    planner_seed: int
    instance: "TaskInstance"
    env: "KitchenEnv"
    reference_plan: list = field(default_factory=list)  # the expert's plan from the initial state (privileged)

    def call_seed(self, step: int, fresh: bool = True) -> int:
        """The seed sent with call `step`. ``fresh``: distinct per step, so a planner that samples does not repeat
        the same failed answer on an unchanged observation; otherwise the episode's one seed, for a planner whose
        answer does not depend on it (greedy decoding), so an unchanged observation makes an identical request.
        Either way a function of (episode, step) only."""
        return (self.planner_seed * 1_000_003 + (step if fresh else 0)) % (2**63)

    def request_id(self, step: int) -> str:
        return f"{self.episode_id.replace('/', '.')}.step{step}"


@dataclass
class PlannerReply:
    """A planner's answer to one call: the response, or why there is none."""

    response: Optional[PlanResponse]
    request_id: Optional[str] = None
    error: Optional[str] = None  # why there is no response (a 4xx, an unparseable request)
    server_errors: int = 0  # failed attempts that were retried before this reply


class EpisodePlanner(ABC):
    """A planner the closed loop can drive. Implementations must be deterministic per (episode, step)."""

    kind: ClassVar[str]

    @classmethod
    @abstractmethod
    def from_config(cls, config: PlannerConfig) -> "EpisodePlanner": ...

    def describe(self) -> dict[str, Any]:
        """What the manifest records about this planner (for an endpoint: its /planners and /version)."""
        return {}

    def label(self) -> str:
        """The default row name of this planner's runs in reports."""
        return self.kind

    def identity(self) -> dict[str, Any]:
        """What decides this planner's results; resuming a run whose identity changed is refused."""
        return {"kind": self.kind}

    def start_episode(self, episode: Episode) -> None:
        """Called once before an episode's first call."""

    @abstractmethod
    def plan(self, observation: Any, episode: Episode, step: int) -> PlannerReply:
        """Answer call `step` of `episode` for `observation` (a sim_harness.env Observation). A planner that
        cannot be reached raises EndpointUnavailable once its outage outlasts the endpoint timeout."""

    def request_key(self, observation: Any, episode: Episode, step: int) -> Optional[str]:
        """The identity of the request call `step` would make, for a planner that promises the same answer to
        the same request (the loop ends an episode that repeats a request whose answer failed); None: no such
        promise, every call is made."""
        return None

    def record_result(self, episode: Episode, step: int, action: Any, ok: bool) -> None:
        """Told after each call what the harness executed (None: nothing) and whether it succeeded."""

    def close(self) -> None:
        """Release connections."""


PLANNERS: dict[str, type[EpisodePlanner]] = {}

# Modules that register harness-side planners; imported on first lookup so that listing them stays cheap.
PLANNER_MODULES: tuple[str, ...] = ("sim_harness.evaluation.planners", "sim_harness.baselines")


def register_planner(kind: str) -> Callable[[type[EpisodePlanner]], type[EpisodePlanner]]:
    def decorate(cls: type[EpisodePlanner]) -> type[EpisodePlanner]:
        if kind in PLANNERS and PLANNERS[kind] is not cls:
            raise ValueError(f"harness-side planner {kind!r} is registered twice")
        cls.kind = kind
        PLANNERS[kind] = cls
        return cls

    return decorate


def planner_kinds() -> list[str]:
    for module in PLANNER_MODULES:
        importlib.import_module(module)
    return sorted(PLANNERS)


def make_planner(kind: str, config: PlannerConfig) -> EpisodePlanner:
    """Build the harness-side planner `kind`; a clear PlannerConfigError when it is unknown or misconfigured."""
    kinds = planner_kinds()
    if kind not in PLANNERS:
        raise PlannerConfigError(f"unknown harness-side planner {kind!r}; known: {', '.join(kinds)}")
    return PLANNERS[kind].from_config(config)


def local_response(
    planner: str,
    actions: list,
    *,
    started: float,
    checkpoint: Optional[CheckpointIdentity] = None,
    mode: str = "never",
    trace: str = "",
    steps: Optional[list] = None,
    usage: Optional[Usage] = None,
) -> PlanResponse:
    """A PlanResponse for a planner that runs inside the harness (no server): real timing, given usage."""
    total_ms = (time.perf_counter() - started) * 1000.0
    return PlanResponse(
        id=f"local-{uuid.uuid4().hex[:12]}",
        planner=planner,
        checkpoint=checkpoint or CheckpointIdentity(name=planner, hash="harness"),
        mode=mode,
        trace=trace,
        steps=steps or [],
        actions=actions,
        invalid_actions=[],
        finish_reason="stop",
        usage=usage or Usage(),
        timing=Timing(decode_ms=total_ms, total_ms=total_ms),
    )


# ----------------------------------------------------------------------------------------------------------------
# The expert: privileged, in-process


@register_planner("expert")
class ExpertEpisodePlanner(EpisodePlanner):
    """The harness's expert planner behind the same loop. It plans once from the simulator state and hands out
    the rest of that plan; when an action fails or the plan runs out early, it plans again from the current state."""

    def __init__(self) -> None:
        from sim_harness.expert import ExpertPlanner, NoPlanFound

        self._expert = ExpertPlanner()
        self._no_plan = NoPlanFound
        self._remaining: list = []

    @classmethod
    def from_config(cls, config: PlannerConfig) -> "ExpertEpisodePlanner":
        return cls()

    def describe(self) -> dict[str, Any]:
        return {"planner": "expert", "privileged": True}

    def start_episode(self, episode: Episode) -> None:
        self._remaining = list(episode.reference_plan)  # the expert's plan from this very state

    def plan(self, observation: Any, episode: Episode, step: int) -> PlannerReply:
        started = time.perf_counter()
        if not self._remaining:
            try:
                self._remaining = list(self._expert.plan(episode.env))
            except self._no_plan as exc:  # after a failed action the state may have no plan: a failed step
                return PlannerReply(response=None, error=f"expert found no plan: {exc}")
        return PlannerReply(response=local_response("expert", list(self._remaining), started=started))

    def record_result(self, episode: Episode, step: int, action: Any, ok: bool) -> None:
        if ok and self._remaining:
            self._remaining.pop(0)
        else:
            self._remaining = []


# ----------------------------------------------------------------------------------------------------------------
# Any /plan endpoint, through the client


@dataclass
class OracleFutures:
    """Mode oracle's privileged input: the expert's plan from some state (as training's future images: the plan
    with widened places) and the scene after each of its subgoals (one RGB array per open or pick-place), rendered
    once in a snapshot that leaves the env as it was; no images when the expert has no plan from there (the
    planner then generates its thoughts).

    Widening the plan's places searches for comfortable spots by trying placements (4 to 9 s an episode state
    here, against about a second for the tiny model's call), so the closed loop keeps one and walks it: when the action
    executed is the plan's next action and succeeds, the state is the one the rollout passed through, and what
    is left of the plan is still the expert's plan from there. Any other outcome drops it; the next call plans
    again from the state as it is."""

    plan: list
    ends: list[int]  # the index of each subgoal's last action, ascending, one per image
    rendered: list
    done: int = 0  # actions of the plan executed so far

    @classmethod
    def plan_from(cls, env: "KitchenEnv") -> "OracleFutures":
        from sim_harness.datagen.clearance import widened_plan
        from sim_harness.datagen.skeleton import pair_subgoal_actions
        from sim_harness.expert import ExpertPlanner, NoPlanFound

        try:
            plan = widened_plan(env, ExpertPlanner())
        except (NoPlanFound, RuntimeError):
            return cls(plan=[], ends=[], rendered=[])
        ends = sorted(group[-1] for group in pair_subgoal_actions(plan, held_at_start=env.held()))
        rendered = []
        with env.snapshot():
            for i, action in enumerate(plan):
                env.step(action)
                if i in ends:
                    rendered.append(env.observe().rgb)
        return cls(plan=plan, ends=ends, rendered=rendered)

    def images(self) -> list:
        """The scenes after the subgoals not yet complete."""
        return [image for end, image in zip(self.ends, self.rendered) if end >= self.done]

    def advance(self, action: Any, ok: bool) -> bool:
        """Follow an executed action; False: it left the plan, and these futures no longer hold."""
        if not ok or action is None or self.done >= len(self.plan) or str(action) != str(self.plan[self.done]):
            return False
        self.done += 1
        return self.done < len(self.plan)


@register_planner("endpoint")
class EndpointPlanner(EpisodePlanner):
    """A planner hosted behind POST /plan (ours, or any server speaking the contract).

    Server errors (5xx, and connection failures) are retried with exponential backoff, honouring Retry-After, and
    counted; once the endpoint has been failing for ``endpoint_timeout_s`` without a break the run stops
    (EndpointUnavailable), to be continued by --resume. A 4xx is this call's failure, with the server's message.

    The contract gives the same answer to the same request and seed. The seed changes per call only for a planner
    that samples (a model at temperature > 0, and the random and Fast Downward baselines, which sample whatever the
    temperature); a greedy model gets the episode's one seed, so its request on an unchanged observation is the
    very request it answered before, and ``request_key`` says so.
    """

    SEED_INDEPENDENT_KINDS = frozenset({"model"})  # kinds whose answer at temperature 0 ignores the seed

    def __init__(self, config: PlannerConfig) -> None:
        from .endpoints import EndpointPool

        if not config.endpoints:
            raise PlannerConfigError("the endpoint planner needs --endpoint URL")
        self.config = config
        self._pool = EndpointPool.connect(
            config.endpoints, planner=config.planner, api_key=config.api_key,
            request_timeout_s=config.request_timeout_s, ready_timeout_s=config.ready_timeout_s,
            backoff_s=config.backoff_s,
        )
        self.info = next(p for p in self._pool.first.planners.planners if p.name == self._pool.planner)
        self.fresh_seed = not (config.temperature == 0 and self.info.kind in self.SEED_INDEPENDENT_KINDS)
        self._outage = Outage(" and ".join(config.endpoints), config.endpoint_timeout_s, config.backoff_s)
        self._prepared: Optional[tuple[str, int, Any]] = None  # (episode id, step, request) built by request_key
        self._oracle: Optional[OracleFutures] = None  # mode oracle: the expert's futures from the current state

    @classmethod
    def from_config(cls, config: PlannerConfig) -> "EndpointPlanner":
        return cls(config)

    def describe(self) -> dict[str, Any]:
        described = {
            "endpoints": self._pool.describe(),  # each server's /planners and /version
            "planner": self.info.name,
            "fresh_seed_per_call": self.fresh_seed,
        }
        if self.config.mode == "oracle":
            # Every call carries rendered future states of the expert's plan: simulator knowledge.
            described["privileged"] = True
            described["oracle"] = "future images of the expert's plan from the current state, one per subgoal"
        return described

    def label(self) -> str:
        # The visual-thought mode only means something for model planners.
        return f"{self.info.name} ({self.config.mode})" if self.info.kind == "model" else self.info.name

    def identity(self) -> dict[str, Any]:
        return {"kind": self.kind, "planner": self.info.name, "planner_kind": self.info.kind, "hash": self.info.hash}

    def _request(self, observation: Any, episode: Episode, step: int):
        """The PlanRequest of call `step` (ValueError: the observation does not make a valid request)."""
        from apivot_client import build_request

        if self._prepared is not None and self._prepared[:2] == (episode.episode_id, step):
            return self._prepared[2]
        request = build_request(
            observation.rgb,
            observation.goal,
            list(observation.objects),
            constraints=list(observation.constraints),
            n_arms=observation.n_arms,
            planner=self.info.name,
            mode=self.config.mode,
            max_new_tokens=self.config.max_new_tokens,
            temperature=self.config.temperature,
            seed=episode.call_seed(step, fresh=self.fresh_seed),
            request_id=episode.request_id(step),
            episode_id=episode.episode_id,
            step=step,
            oracle_images=self._oracle_images(episode) if self.config.mode == "oracle" else None,
        )
        self._prepared = (episode.episode_id, step, request)
        return request

    def start_episode(self, episode: Episode) -> None:
        self._oracle = None

    def _oracle_images(self, episode: Episode) -> list:
        if self._oracle is None:
            self._oracle = OracleFutures.plan_from(episode.env)
        return self._oracle.images()

    def record_result(self, episode: Episode, step: int, action: Any, ok: bool) -> None:
        if self._oracle is not None and not self._oracle.advance(action, ok):
            self._oracle = None

    def request_key(self, observation: Any, episode: Episode, step: int) -> Optional[str]:
        import hashlib

        try:
            request = self._request(observation, episode, step)
        except ValueError:
            return None
        # What the planner sees, seed included; the ids that only label the call are left out.
        canonical = request.model_dump_json(exclude={"request_id", "step"})
        return hashlib.sha256(canonical.encode()).hexdigest()

    def plan(self, observation: Any, episode: Episode, step: int) -> PlannerReply:
        from apivot_client import ClientError, PlannerConnectionError, ServerError

        request_id = episode.request_id(step)
        try:
            request = self._request(observation, episode, step)
        except ValueError as exc:  # the observation does not make a valid request (no visible object, say)
            error = f"observation is not a valid request: {exc}"
            return PlannerReply(response=None, request_id=request_id, error=error)
        server_errors = 0
        last_error: BaseException = PlannerConnectionError("no endpoint answers /ready")
        while True:
            member = self._pool.pick()
            if member is None:  # every endpoint is failing: wait (the run stops past the endpoint timeout)
                delay = self._outage.failed(last_error, getattr(last_error, "retry_after", None))
                time.sleep(min(delay, self._pool.next_retry_in()))
                continue
            try:
                response = member.client.send(request)
            except ClientError as exc:  # an answer: this call's failure, not the endpoint's
                self._pool.answered(member)
                self._outage.answered()
                return PlannerReply(response=None, request_id=request_id, error=str(exc), server_errors=server_errors)
            except (ServerError, PlannerConnectionError) as exc:
                self._pool.failed(member, exc, getattr(exc, "retry_after", None))
                last_error = exc
                server_errors += 1
                continue
            self._pool.answered(member)
            self._outage.answered()
            return PlannerReply(response=response, request_id=request_id, server_errors=server_errors)

    def close(self) -> None:
        self._pool.close()
