"""Reflect-VLM-style planning (seed appendix C.3; Feng et al., "Reflective Planning"): propose, imagine, reflect.

At every call any /plan endpoint (asked exactly as the ``endpoint`` planner asks it) proposes a plan; its first
``n`` actions (5, as in Reflect-VLM) are rolled out in a private copy of the scene, and the outcome goes back to the
same endpoint, which answers again; the revised plan's first action is what the loop executes. ``rounds`` repeats
imagine-and-reflect on the revision.

Adapted from Reflect-VLM, and why:
- The dynamics model is the simulator itself, rolled out in ``env.snapshot()`` (the seed's Reflect-VLM uses a
  diffusion model): privileged, and marked so in the manifest. Our actions can fail, so the rollout stops at the
  first action that fails and reports the simulator's reason; Reflect-VLM's assembly actions always "execute".
- The /plan contract carries one image and fact lines, so the reflection is sent as fact lines after the scene's own
  (Reflect-VLM's reflection prompt, in our action language): the planned actions, that only the first is executed,
  what the future state would be if they were executed in order — its facts, read from the imagined scene, and the
  failure if one action fails — and the instruction to change the plan if it leads to an undesired state. The
  imagined scene's image is kept in the reply's trace description only as its facts; Reflect-VLM gives the VLM the
  image itself, which this contract cannot carry.
- Reflect-VLM trains its VLM on reflection data; a planner that never saw such lines is asked all the same, as the
  seed's protocol does, so the row measures what reflecting adds to that planner.

The reply is the reflection call's response (its trace prefixed by the proposal and the rollout, so the logs show
what was imagined), with the token usage of all calls summed.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any, Optional

from apivot_client.models import Action, Usage

from sim_harness.evaluation.planners import (
    Episode,
    EndpointPlanner,
    EpisodePlanner,
    PlannerConfig,
    PlannerConfigError,
    PlannerReply,
    register_planner,
)

DEFAULT_HORIZON = 5  # Reflect-VLM's "next five steps"
DEFAULT_ROUNDS = 1


@dataclass(frozen=True)
class Rollout:
    """The proposal executed in a private copy of the scene."""

    plan: list[Action]  # the actions rolled out (the first n of the proposal)
    executed: int  # how many executed before one failed (all of them when none did)
    failure: Optional[str]  # "<action> fails: <reason>" for the first that failed
    facts: list[str]  # the imagined final scene's fact lines
    success: bool  # the goal holds in the imagined final scene


def roll_out(env, plan: list[Action]) -> Rollout:
    """Execute ``plan`` in a snapshot of the env (left unchanged) until an action fails."""
    with env.snapshot():
        executed, failure = 0, None
        for action in plan:
            result = env.step(action)
            if not result.ok:
                failure = f"{action} fails: {result.reason}"
                break
            executed += 1
        facts = [f.line() for f in env.facts()]
        success = bool(env.success())
    return Rollout(plan, executed, failure, facts, success)


def reflection_lines(rollout: Rollout) -> list[str]:
    """The reflection, as fact lines: Reflect-VLM's reflection prompt in our action language."""
    planned = ", ".join(str(a) for a in rollout.plan)
    lines = [f"The next {len(rollout.plan)} steps planned are [{planned}], of which only the first is executed"]
    if rollout.failure is not None:
        done = ", ".join(str(a) for a in rollout.plan[: rollout.executed]) or "nothing"
        lines.append(f"If the plan were executed in order, after [{done}] the next action would fail: {rollout.failure}")
    else:
        outcome = "the goal would hold" if rollout.success else "the goal would not hold yet"
        lines.append(f"If the plan were executed in order, every action would succeed and {outcome}")
    lines += [f"In that future state, {fact}" for fact in rollout.facts]
    lines.append("Choose the immediate next action; modify the plan if it leads to an undesired future state")
    return lines


def _summed(usages: list[Usage]) -> Usage:
    fields = Usage.model_fields
    return Usage(**{name: sum(getattr(u, name) for u in usages) for name in fields})


@register_planner("reflect_vlm")
class ReflectVlmPlanner(EpisodePlanner):
    """Reflect-VLM-style: propose (any /plan endpoint), imagine (the simulator), reflect (the same endpoint).

    Options (``--option key=value``): ``n`` actions rolled out (5), ``rounds`` of reflection (1)."""

    def __init__(self, config: PlannerConfig) -> None:
        try:
            self.n = int(config.options.get("n", DEFAULT_HORIZON))
            self.rounds = int(config.options.get("rounds", DEFAULT_ROUNDS))
        except ValueError as exc:
            raise PlannerConfigError(f"reflect_vlm options n and rounds must be integers: {exc}") from exc
        if self.n < 1 or self.rounds < 1:
            raise PlannerConfigError(f"reflect_vlm needs n >= 1 and rounds >= 1, got n={self.n}, rounds={self.rounds}")
        self._vlm = EndpointPlanner(config)

    @classmethod
    def from_config(cls, config: PlannerConfig) -> "ReflectVlmPlanner":
        return cls(config)

    def describe(self) -> dict[str, Any]:
        return {"vlm": self._vlm.describe(), "dynamics": "the simulator (privileged), in place of a diffusion model",
                "n": self.n, "rounds": self.rounds, "privileged": True}

    def label(self) -> str:
        return f"Reflect-VLM ({self._vlm.label()})"

    def identity(self) -> dict[str, Any]:
        return {"kind": self.kind, "vlm": self._vlm.identity(), "n": self.n, "rounds": self.rounds}

    def plan(self, observation: Any, episode: Episode, step: int) -> PlannerReply:
        reply = self._vlm.plan(observation, episode, step)
        answered = [reply]  # every call made, for the token usage
        notes = []
        for _ in range(self.rounds):
            if reply.response is None or not reply.response.actions:
                break
            rollout = roll_out(episode.env, list(reply.response.actions)[: self.n])
            lines = reflection_lines(rollout)
            notes.append("\n".join(["[proposal] " + ", ".join(str(a) for a in rollout.plan), *lines]))
            revision = self._vlm.plan(replace(observation, constraints=list(observation.constraints) + lines),
                                      episode, step)
            answered.append(revision)
            if revision.response is None or not revision.response.actions:
                break  # no usable revision: the proposal stands, as in Reflect-VLM
            reply = revision
        if reply.response is None or not notes:
            return reply
        usage = _summed([r.response.usage for r in answered if r.response is not None])
        trace = "\n".join(notes + ["[answer] " + reply.response.trace])
        return replace(reply, response=reply.response.model_copy(update={"usage": usage, "trace": trace}))

    def close(self) -> None:
        self._vlm.close()
