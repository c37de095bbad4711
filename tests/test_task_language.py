"""Goal sentences and fact lines: every form the harness writes parses back to what it said."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from apivot_client.task_language import Fact, Goal, GoalParseError, category, format_list, parse_fact, parse_goal

name = st.from_regex(r"[a-z]{2,10}_[0-9]{1,2}", fullmatch=True)


@given(st.lists(name, min_size=1, max_size=8, unique=True), name)
def test_containment_goal_round_trips(objects, region):
    goal = Goal("containment", tuple(objects), region=region)
    assert parse_goal(goal.sentence()) == goal


@given(st.lists(name, min_size=2, max_size=10, unique=True), st.lists(name, min_size=3, max_size=3, unique=True))
def test_sorting_and_storing_goals_round_trip(objects, others):
    c1, c2, region = others
    for goal in (Goal("sorting", tuple(objects), (c1, c2)), Goal("storing_leftovers", tuple(objects), (c1, c2), region)):
        assert parse_goal(goal.sentence()) == goal


def test_goal_parsing_tolerates_case_and_spacing():
    goal = parse_goal("  place BOWL_1,  bowl_2 and bowl_3   inside minifridge_1 ")
    assert goal.family == "containment" and goal.objects == ("BOWL_1", "bowl_2", "bowl_3")


@pytest.mark.parametrize(
    "sentence",
    [
        "Put the bowls away.",
        "Place inside minifridge_1.",
        "Sort a_1 by food type into b_1 and b_2, one food type per container, then store b_1 and c_1 inside f_1.",
        "Place bowl 1 inside minifridge_1.",
    ],
)
def test_unparseable_goals_raise_with_a_reason(sentence):
    with pytest.raises(GoalParseError) as err:
        parse_goal(sentence)
    assert str(err.value)


@given(st.sampled_from(["door_closed", "door_open", "inside", "on", "held"]), name, name)
def test_fact_lines_round_trip(kind, subject, other):
    fact = Fact(kind, subject, other if kind in ("inside", "on") else None)
    assert parse_fact(fact.line()) == fact


def test_free_text_is_not_a_fact():
    assert parse_fact("the kitchen is tidy") is None


def test_helpers():
    assert category("cutting_board_2") == "cutting_board" and category("counter") == "counter"
    assert format_list(["a"]) == "a" and format_list(["a", "b", "c"]) == "a, b and c"
