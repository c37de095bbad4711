"""VLM-TAMP-style planning (seed appendix C.3): a VLM proposes subgoals, the harness's own planner makes them executable.

At every call the VLM — any /plan endpoint, asked exactly as the ``endpoint`` planner asks it — answers the current
observation; its parsed actions are the subgoal sequence: ``open(x)`` (x's door is open), ``pick(x)`` (x is held),
``place(x, t, u, v)`` (x rests in or on t; the point is ignored). Each subgoal in turn is then refined into
executable actions by the expert's task-and-placement search, privileged as in the seed (the downstream planner
sees the simulator): a closed door on the way is opened, a full hand is emptied onto the counter, and a place is
packed together with the later subgoals bound for the same region, clearing obstacles out of it if it must
(``ExpertPlanner.fill_region``). Refinement stops at the first subgoal that cannot be made executable, and says why.

The reply is the VLM's own response — its trace, reasoning steps, usage and timing — with the refined actions in
place of the subgoals, so the token usage in every log is the VLM's.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any, Optional

from apivot_client.models import Action, InvalidAction

from sim_harness.evaluation.planners import (
    Episode,
    EndpointPlanner,
    EpisodePlanner,
    PlannerConfig,
    PlannerReply,
    register_planner,
)


class Unrefinable(Exception):
    """A subgoal the geometric planner cannot make executable from the current state (the message says why)."""


def refine(env, subgoals: list[Action], expert) -> tuple[list[Action], Optional[InvalidAction]]:
    """Executable actions achieving ``subgoals`` in order from the env's state, and the subgoal it stopped at (with
    the reason), if any. Every returned action was executed successfully in a snapshot; the env is left unchanged."""
    actions: list[Action] = []
    covered: set[int] = set()  # later place subgoals already achieved by an earlier packing
    with env.snapshot():
        for index, subgoal in enumerate(subgoals):
            if index in covered:
                continue
            try:
                actions += _refine_one(env, subgoals, index, covered, expert)
            except Unrefinable as exc:
                return actions, InvalidAction(line=str(subgoal), reason=f"VLM-TAMP cannot refine this subgoal: {exc}")
    return actions, None


def _refine_one(env, subgoals: list[Action], index: int, covered: set[int], expert) -> list[Action]:
    subgoal = subgoals[index]
    obj = subgoal.object
    if subgoal.op == "open":
        if env.spec(obj).door is None:
            raise Unrefinable(f"{obj} has no door")
        if env.door_open(obj):
            return []
        return _free_a_hand(env, expert) + _execute(env, Action(op="open", object=obj))
    if subgoal.op == "pick":
        following = subgoals[index + 1] if index + 1 < len(subgoals) else None
        if obj in env.hands or (following is not None and following.op == "place" and following.object == obj):
            return []  # held already, or the place that follows picks it
        return _free_a_hand(env, expert) + _execute(env, Action(op="pick", object=obj))
    target = subgoal.target
    if obj not in env.held() and (env.inside(obj, target) or env.parent(obj) == target):
        return []
    steps: list[Action] = []
    if env.spec(target).door is not None and not env.door_open(target):
        steps += _free_a_hand(env, expert) + _execute(env, Action(op="open", object=target))
    if obj not in env.hands:
        steps += _free_a_hand(env, expert)
    later = {
        j: s.object
        for j, s in enumerate(subgoals)
        if j > index and s.op == "place" and s.target == target and s.object != obj and not env.inside(s.object, target)
    }
    # Pack this object with the later ones bound for the same region (room kept for them); alone if they cannot.
    for group in ([obj, *dict.fromkeys(later.values())], [obj]) if later else ([obj],):
        moves = expert.fill_region(env, target, group)
        if moves is not None:
            covered.update(j for j, o in later.items() if o in group)
            return steps + moves[0]
    raise Unrefinable(f"no collision-free placement of {obj} in or on {target} was found")


def _free_a_hand(env, expert) -> list[Action]:
    """Nothing when a hand is free; else the first held object goes onto the counter."""
    if any(h is None for h in env.hands):
        return []
    held = env.hands[0]
    put_down = expert.clear_to_counter(env, [held])
    if put_down is None:
        raise Unrefinable(f"no free hand, and no room on the counter to put {held} down")
    return put_down


def _execute(env, action: Action) -> list[Action]:
    result = env.step(action)
    if not result.ok:
        raise Unrefinable(f"{action} fails: {result.reason}")
    return [action]


@register_planner("vlm_tamp")
class VlmTampPlanner(EpisodePlanner):
    """VLM-TAMP-style: subgoals from a /plan endpoint (``--endpoint``, ``--planner``), refined by the expert."""

    def __init__(self, config: PlannerConfig) -> None:
        from sim_harness.expert import ExpertPlanner

        self._vlm = EndpointPlanner(config)
        self._expert = ExpertPlanner()

    @classmethod
    def from_config(cls, config: PlannerConfig) -> "VlmTampPlanner":
        return cls(config)

    def describe(self) -> dict[str, Any]:
        return {"vlm": self._vlm.describe(), "refiner": "sim_harness.expert placement search", "privileged": True}

    def label(self) -> str:
        return f"VLM-TAMP ({self._vlm.label()})"

    def identity(self) -> dict[str, Any]:
        return {"kind": self.kind, "vlm": self._vlm.identity()}

    def plan(self, observation: Any, episode: Episode, step: int) -> PlannerReply:
        reply = self._vlm.plan(observation, episode, step)
        if reply.response is None or not reply.response.actions:
            return reply
        actions, stopped = refine(episode.env, list(reply.response.actions), self._expert)
        invalid = list(reply.response.invalid_actions)
        if stopped is not None:
            invalid.append(stopped)
        elif not actions:
            invalid.append(InvalidAction(line="", reason="VLM-TAMP: every subgoal already holds; nothing to refine"))
        return replace(reply, response=reply.response.model_copy(update={"actions": actions, "invalid_actions": invalid}))

    def close(self) -> None:
        self._vlm.close()
