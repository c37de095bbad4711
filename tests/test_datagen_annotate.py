"""Dataset annotations without the simulator: constraint typing and tightness, modality thresholds, the
deterministic expander, and that every rendered trace parses back with the planner's own grammar."""

from __future__ import annotations

import random

import pytest

from apivot_client.models import Action
from planner.grammar import ReferenceStep, parse_output, render_trace
from apivot_client.task_language import parse_goal
from sim_harness.datagen.expand import StepView, TemplateExpander
from sim_harness.datagen.modality import ModalityPolicy, assign, threshold_for_share
from sim_harness.datagen.skeleton import PlacementMetrics, Subgoal, classify, pair_subgoal_actions
from sim_harness.evaluation.constraint_types import constraint_type as read_constraint_type

CONTAIN = parse_goal("Place bowl_1, bowl_2 and bowl_3 inside minifridge_1.")
SORT = parse_goal("Sort tomato_1, tomato_2 and zucchini_1 by food type into braiser_1 and braiser_2, one food type per container.")


def metrics(before: float, footprint: float, after: float, remaining: float = 0.0, **kw) -> PlacementMetrics:
    return PlacementMetrics(
        target="minifridge_1",
        target_free_area_before=before,
        object_footprint=footprint,
        target_free_area_after=after,
        remaining_goal_footprint=remaining,
        **kw,
    )


def test_a_large_bowl_into_a_nearly_full_fridge_is_current_geometric_and_tight():
    kind, tightness = classify("place", metrics(before=0.050, footprint=0.042, after=0.008))
    assert kind == "current_geometric"
    assert tightness == pytest.approx(0.84)


def test_a_small_bowl_that_must_leave_room_for_a_large_one_is_future_feasibility():
    kind, tightness = classify("place", metrics(before=0.090, footprint=0.015, after=0.075, remaining=0.060))
    assert kind == "future_geometric_feasibility"
    assert tightness == pytest.approx(0.8)


def test_opening_a_door_is_symbolic_and_roomy_placements_are_unconstrained():
    assert classify("open", None) == ("symbolic_precondition", 0.0)
    kind, tightness = classify("place", metrics(before=0.300, footprint=0.020, after=0.280, remaining=0.030))
    assert kind == "unconstrained" and tightness < 0.25


def test_clearing_an_obstacle_is_typed_by_the_room_the_goal_objects_still_need():
    m = PlacementMetrics(
        target="counter_1",
        target_free_area_before=0.8,
        object_footprint=0.02,
        target_free_area_after=0.78,
        remaining_goal_footprint=0.0,
        cleared_region="minifridge_1",
        cleared_region_free_area_before=0.05,
        cleared_region_remaining_goal_footprint=0.06,
    )
    assert classify("place", m) == ("future_geometric_feasibility", 1.0)


def test_pick_place_pairs_are_grouped_by_object_even_when_two_arms_interleave():
    plan = [
        Action(op="open", object="minifridge_1"),
        Action(op="pick", object="bowl_1"),
        Action(op="pick", object="bowl_2"),
        Action(op="place", object="bowl_2", target="minifridge_1", point=(500, 400)),
        Action(op="place", object="bowl_1", target="minifridge_1", point=(550, 400)),
    ]
    assert pair_subgoal_actions(plan) == [(0,), (2, 3), (1, 4)]
    with pytest.raises(ValueError, match="^action 2 places bowl_2, which was never picked$"):
        pair_subgoal_actions(plan[:1] + plan[3:4])
    with pytest.raises(ValueError, match="^the plan ends holding bowl_1, bowl_2$"):
        pair_subgoal_actions(plan[:3])
    with pytest.raises(ValueError, match="^action 3 picks bowl_1, which is already held$"):
        pair_subgoal_actions(plan[:2] + plan[1:2])
    # From mid-episode, with bowl_1 already in hand: its place is a subgoal of its own.
    assert pair_subgoal_actions(plan[2:], held_at_start=["bowl_1"]) == [(0, 1), (2,)]
    with pytest.raises(ValueError, match="ends holding"):
        pair_subgoal_actions(plan[2:4], held_at_start=["bowl_1"])


def test_threshold_search_hits_the_share_it_can_and_caps_the_rest():
    rng = random.Random(0)
    tightness = [rng.random() for _ in range(180)]
    n_steps = 200  # 20 symbolic steps that can never get a visual thought
    for share in (0.75, 0.5, 0.25):
        threshold = threshold_for_share(tightness, n_steps, share)
        assert sum(t >= threshold for t in tightness) == round(share * n_steps)
    assert sum(t >= threshold_for_share(tightness, n_steps, 0.95) for t in tightness) == 180
    assert sum(t >= threshold_for_share(tightness, n_steps, 0.0) for t in tightness) == 0


def test_threshold_search_never_splits_equal_tightness():
    values = [1.0] * 50 + [0.5] * 50
    threshold = threshold_for_share(values, 100, 0.3)
    assert threshold in (0.75, 0.0) or threshold > 1.0
    assert sum(v >= threshold for v in values) in (0, 50)


def test_strategies_label_the_same_steps_differently():
    types = ["symbolic_precondition", "current_geometric", "unconstrained", "future_geometric_feasibility"]
    tight = [0.0, 0.9, 0.1, 0.6]
    assert assign(ModalityPolicy("always"), "e", types, tight, None) == [True] * 4
    assert assign(ModalityPolicy("text"), "e", types, tight, None) == [False] * 4
    assert assign(ModalityPolicy("adaptive"), "e", types, tight, 0.5) == [False, True, False, True]
    # Unconstrained steps stay text at any threshold: their trace says nothing needs checking.
    assert assign(ModalityPolicy("adaptive"), "e", types, tight, 0.0) == [False, True, False, True]
    draws = [assign(ModalityPolicy("random", p=0.5, seed=3), f"e{i}", types, tight, None) for i in range(200)]
    share = sum(map(sum, draws)) / 800
    assert 0.42 < share < 0.58
    assert draws == [assign(ModalityPolicy("random", p=0.5, seed=3), f"e{i}", types, tight, None) for i in range(200)]
    with pytest.raises(ValueError, match="share"):
        ModalityPolicy("adaptive", share=1.5)
    with pytest.raises(ValueError, match="unknown modality strategy"):
        ModalityPolicy("sometimes")  # type: ignore[arg-type]


# ----------------------------------------------------------------------------------------------------------------
# Expansion


def containment_steps() -> tuple[list[Subgoal], list[Action]]:
    plan = [
        Action(op="open", object="minifridge_1"),
        Action(op="pick", object="bowl_3"),
        Action(op="place", object="bowl_3", target="counter_1", point=(200, 700)),
        Action(op="pick", object="bowl_1"),
        Action(op="place", object="bowl_1", target="minifridge_1", point=(480, 350)),
        Action(op="pick", object="bowl_2"),
        Action(op="place", object="bowl_2", target="minifridge_1", point=(560, 350)),
    ]
    clear = PlacementMetrics(
        target="counter_1", target_free_area_before=0.8, object_footprint=0.02, target_free_area_after=0.78,
        remaining_goal_footprint=0.0, cleared_region="minifridge_1", cleared_region_free_area_before=0.05,
        cleared_region_remaining_goal_footprint=0.045,
    )
    future = metrics(before=0.07, footprint=0.02, after=0.05, remaining=0.04)
    current = metrics(before=0.03, footprint=0.027, after=0.003)
    subgoals = [
        Subgoal(kind="open", purpose="satisfy_precondition", constraint_type="symbolic_precondition", tightness=0.0,
                object="minifridge_1", actions=(0,)),
        Subgoal(kind="place", placement="obstacle_clearing", purpose="clear_obstacle",
                constraint_type=classify("place", clear)[0], tightness=classify("place", clear)[1], object="bowl_3",
                target="counter_1", source="minifridge_1", actions=(1, 2), metrics=clear,
                remaining_goal_objects=("bowl_1", "bowl_2")),
        Subgoal(kind="place", placement="goal_placement", purpose="advance_task",
                constraint_type=classify("place", future)[0], tightness=classify("place", future)[1], object="bowl_1",
                target="minifridge_1", source="counter_1", actions=(3, 4), metrics=future,
                remaining_goal_objects=("bowl_2",)),
        Subgoal(kind="place", placement="goal_placement", purpose="advance_task",
                constraint_type=classify("place", current)[0], tightness=classify("place", current)[1],
                object="bowl_2", target="minifridge_1", source="counter_1", actions=(5, 6), metrics=current),
    ]
    return subgoals, plan


OBJECTS = ["minifridge_1", "counter_1", "bowl_1", "bowl_2", "bowl_3"]


@pytest.mark.parametrize("style", ["apivot", "text"])
def test_expanded_traces_render_and_parse_back_to_the_plan(style):
    subgoals, plan = containment_steps()
    for seed in range(20):
        vts = [False, True, True, seed % 2 == 0] if style == "apivot" else [False] * 4
        views = [StepView(s, vt) for s, vt in zip(subgoals, vts)]
        texts = TemplateExpander(seed).expand(f"ex{seed}", CONTAIN, views, style)
        assert len(texts) == 4
        trace = render_trace([ReferenceStep(t, vt) for t, vt in zip(texts, vts)], plan, style=style, k=16)
        parsed = parse_output(trace, OBJECTS, style=style)
        assert parsed.actions == plan and not parsed.invalid_actions
        assert [s.visual_thought for s in parsed.steps] == vts
        assert parsed.visual_thoughts == sum(vts)
        if style == "apivot":
            assert trace.count("<|vt_pad|>") == 16 * sum(vts)


def test_expander_is_deterministic_varied_and_closes_only_the_last_step():
    subgoals, _ = containment_steps()
    views = [StepView(s, s.constraint_type != "symbolic_precondition") for s in subgoals]
    first = [TemplateExpander(0).expand(f"ex{i}", CONTAIN, views, "apivot") for i in range(60)]
    again = [TemplateExpander(0).expand(f"ex{i}", CONTAIN, views, "apivot") for i in range(60)]
    assert first == again
    for j in range(4):
        assert len({texts[j] for texts in first}) >= 20, "each step should read differently across examples"
    closing = ("final answer", "final plan")
    for texts in first:
        assert any(c in texts[-1] for c in closing)
        assert not any(c in t for t in texts[:-1] for c in closing)
        for text in texts:
            n_sentences = text.count(". ") + 1
            assert 3 <= n_sentences <= 5, text  # intention (+ progress), constraint, modality; + closing


def test_a_step_whose_object_is_already_held_says_so():
    subgoals, _ = containment_steps()
    texts = {TemplateExpander(s).expand("e", CONTAIN, [StepView(subgoals[3], True, held=True)], "apivot")[0] for s in range(30)}
    assert all(any(w in t for w in ("holding", "in my hand", "hold ")) for t in texts)


def test_key_constraint_sentences_read_back_as_their_constraint_type():
    """The evaluator reads constraint types from a planner's words (seed Fig. 7); the reference traces must use
    words it reads back as the step's annotated type."""
    subgoals, _ = containment_steps()
    for seed in range(40):
        for vt in (False, True):
            views = [StepView(s, vt) for s in subgoals]
            for s, text in zip(subgoals, TemplateExpander(seed).expand(f"e{seed}", CONTAIN, views, "apivot")):
                assert read_constraint_type(text) == s.constraint_type, text


def test_sorting_steps_name_the_food_type_and_the_assignment():
    m = PlacementMetrics(target="braiser_1", target_free_area_before=0.06, object_footprint=0.02,
                         target_free_area_after=0.04, remaining_goal_footprint=0.03)
    first = Subgoal(kind="place", placement="goal_placement", purpose="advance_task",
                    constraint_type="future_geometric_feasibility", tightness=0.75, object="tomato_1",
                    target="braiser_1", source="counter_1", actions=(0, 1), metrics=m,
                    remaining_goal_objects=("tomato_2",), first_into_target=True)
    texts = [TemplateExpander(s).expand("e", SORT, [StepView(first, True)], "apivot")[0] for s in range(12)]
    assert all("tomato" in t and "braiser_1" in t for t in texts)
    assert any("assign" in t or "container for" in t or "choose" in t for t in texts)
