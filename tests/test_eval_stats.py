"""Summary and confidence-interval math of the evaluator."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from sim_harness.evaluation.records import EpisodeRecord
from sim_harness.evaluation.stats import (Z_95, place_landing_by_order, sign_test_p, success_by_goal_objects, summarize,
                                         wilson_interval)


@pytest.mark.parametrize(
    "successes, n, expected",
    [  # reference values of the Wilson score interval at 95 %
        (0, 10, (0.0, 0.2775)),
        (5, 10, (0.2366, 0.7634)),
        (10, 10, (0.7225, 1.0)),
        (47, 100, (0.3751, 0.5671)),
        (1, 1, (0.2065, 1.0)),
    ],
)
def test_wilson_matches_reference_values(successes, n, expected):
    lo, hi = wilson_interval(successes, n)
    assert lo == pytest.approx(expected[0], abs=1e-4) and hi == pytest.approx(expected[1], abs=1e-4)


@given(st.integers(1, 2000).flatmap(lambda n: st.tuples(st.integers(0, n), st.just(n))))
def test_wilson_bounds_are_where_the_score_test_is_exactly_at_z(case):
    # The Wilson interval is {p : |phat - p| <= z * sqrt(p (1 - p) / n)}; an interior bound solves it with equality.
    k, n = case
    phat = k / n
    lo, hi = wilson_interval(k, n)
    assert 0.0 <= lo <= phat <= hi <= 1.0
    for bound in (lo, hi):
        if 0.0 < bound < 1.0:
            assert abs(phat - bound) == pytest.approx(Z_95 * math.sqrt(bound * (1 - bound) / n), rel=1e-6, abs=1e-12)
    mirrored = wilson_interval(n - k, n)
    assert (lo, hi) == pytest.approx((1 - mirrored[1], 1 - mirrored[0]), abs=1e-12)


def test_wilson_refuses_impossible_counts_and_has_no_interval_without_trials():
    assert wilson_interval(0, 0) is None
    with pytest.raises(ValueError, match="successes"):
        wilson_interval(3, 2)


def _episode(index, success, *, calls, completion, reasoning, trace_steps, with_vt, reason=None):
    return EpisodeRecord(
        index=index, episode_id=f"containment/id/{index}", suite="containment/id", family="containment",
        split="id", seed=0, planner_seed=index, success=success, steps=calls, planner_calls=calls,
        failed_steps=0 if success else calls, invalid_responses=0, failure_reason=reason, max_steps=10,
        completion_tokens=completion, reasoning_tokens=reasoning, trace_steps=trace_steps,
        trace_steps_with_visual_thought=with_vt, visual_thoughts=with_vt, planner_ms=100.0 * calls, wall_s=2.0,
    )


def test_summary_figures():
    episodes = [
        _episode(0, True, calls=2, completion=300, reasoning=200, trace_steps=6, with_vt=3),
        _episode(1, False, calls=4, completion=500, reasoning=400, trace_steps=10, with_vt=1, reason="max_steps"),
        _episode(2, True, calls=3, completion=100, reasoning=50, trace_steps=4, with_vt=0),
    ]
    s = summarize(episodes)
    assert (s["episodes"], s["successes"]) == (3, 2)
    assert s["success_rate"] == pytest.approx(2 / 3)
    assert s["ci95"] == pytest.approx(list(wilson_interval(2, 3)))
    assert s["mean_steps"] == pytest.approx(3.0)
    assert s["mean_steps_successful"] == pytest.approx(2.5)
    assert s["mean_completion_tokens"] == pytest.approx(900 / 9)  # per planner call: the length of one trace
    assert s["mean_completion_tokens_per_episode"] == pytest.approx(300.0)
    assert s["visual_thought_rate"] == pytest.approx(4 / 20)  # share of trace steps, not of calls
    assert s["failure_reasons"] == {"max_steps": 1}
    assert s["mean_planner_ms_per_call"] == pytest.approx(100.0)


def test_summary_of_planners_without_traces_has_no_visual_thought_rate():
    s = summarize([_episode(0, True, calls=3, completion=0, reasoning=0, trace_steps=0, with_vt=0)])
    assert s["visual_thought_rate"] is None and s["mean_completion_tokens"] == 0
    empty = summarize([])
    assert empty["episodes"] == 0 and empty["success_rate"] is None and empty["ci95"] is None


def test_unsettled_and_repeated_failures_are_counted_apart():
    kw = dict(calls=2, completion=0, reasoning=0, trace_steps=0, with_vt=0)
    episodes = [_episode(0, False, reason="unsettled", **kw), _episode(1, False, reason="repeated_failure", **kw),
                _episode(2, False, reason="repeated_failure", **kw), _episode(3, False, reason="max_steps", **kw),
                _episode(4, True, **kw)]
    s = summarize(episodes)
    assert (s["unsettled"], s["repeated_failures"]) == (1, 2)
    assert s["failure_reasons"] == {"max_steps": 1, "repeated_failure": 2, "unsettled": 1}


def test_success_by_goal_objects_and_place_landing_by_order():
    kw = dict(calls=4, completion=0, reasoning=0, trace_steps=0, with_vt=0)
    episodes = [
        _episode(0, True, **kw).model_copy(update={"n_goal_objects": 2, "places": [True, True]}),
        # a failed place, then the same order again: both count at order 1 (one place had landed before)
        _episode(1, False, **kw).model_copy(update={"n_goal_objects": 2, "places": [True, False, False]}),
        _episode(2, False, **kw).model_copy(update={"n_goal_objects": 1, "places": [False]}),
        _episode(3, True, **kw).model_copy(update={"n_goal_objects": 3, "places": [True, True, True]}),
        _episode(4, True, **kw),  # recorded neither: counted in neither
    ]
    assert success_by_goal_objects(episodes) == {1: (0, 1), 2: (1, 2), 3: (1, 1)}
    assert place_landing_by_order(episodes) == [(3, 4), (2, 4), (1, 1)]
    s = summarize(episodes)
    assert s["success_by_goal_objects"] == {"1": {"successes": 0, "episodes": 1}, "2": {"successes": 1, "episodes": 2},
                                            "3": {"successes": 1, "episodes": 1}}
    assert s["place_landing_by_order"][1] == {"landed_before": 1, "landed": 2, "tried": 4}
    assert place_landing_by_order([_episode(0, False, **kw)]) == [] and success_by_goal_objects([]) == {}


@pytest.mark.parametrize(
    "only_a, only_b, expected",
    [  # two-sided exact binomial tests at 1/2 (scipy.stats.binomtest(k, n).pvalue)
        (4, 2, 0.6875),
        (8, 0, 0.0078125),
        (5, 15, 0.04138946533203125),
        (16, 8, 0.15158963203430176),
        (3, 3, 1.0),
        (0, 0, 1.0),
    ],
)
def test_sign_test_matches_the_exact_binomial_test(only_a, only_b, expected):
    assert sign_test_p(only_a, only_b) == pytest.approx(expected, rel=1e-12)
    assert sign_test_p(only_b, only_a) == sign_test_p(only_a, only_b)


def test_sign_test_refuses_negative_counts():
    with pytest.raises(ValueError, match="only_b=-1"):
        sign_test_p(2, -1)
