"""The trace and action grammar: what parses, what is rejected and why, and that rendering round-trips."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from apivot_client.models import Action
from planner.grammar import (
    ReferenceStep,
    format_action,
    parse_action_line,
    parse_output,
    render_trace,
    visual_thought_span,
)

OBJECTS = ["bowl_1", "bowl_2", "minifridge_1", "counter_1", "zucchini_1"]

names = st.sampled_from(OBJECTS)
coords = st.integers(min_value=0, max_value=1000)


@st.composite
def actions(draw) -> Action:
    op = draw(st.sampled_from(["open", "pick", "place"]))
    obj = draw(names)
    if op != "place":
        return Action(op=op, object=obj)
    target = draw(names.filter(lambda n: n != obj))
    return Action(op="place", object=obj, target=target, point=(draw(coords), draw(coords)))


def _noisy(action: Action, draw) -> str:
    """The same action written the way a model might: odd case, quotes, spacing, bullets, trailing punctuation."""
    case = draw(st.sampled_from([str.lower, str.upper, str.title, lambda s: s]))
    quote = draw(st.sampled_from(["", "'", '"']))
    sp = draw(st.sampled_from(["", " ", "  "]))
    bullet = draw(st.sampled_from(["", "- ", "1. ", "* ", "3) "]))
    tail = draw(st.sampled_from(["", ";", "."]))
    args = [f"{quote}{case(action.object)}{quote}"]
    if action.op == "place":
        args.append(f"{quote}{case(action.target)}{quote}")
        u, v = (int(c) for c in action.point)
        args += [str(u), str(v)] if draw(st.booleans()) else [f"[{u}", f"{v}]"]
    return f"{bullet}{case(action.op)}{sp}({sp}{(',' + sp).join(args)}{sp}){tail}"


@settings(max_examples=300, deadline=None)
@given(st.data())
def test_noisy_action_lines_parse_to_the_same_action(data):
    action = data.draw(actions())
    line = _noisy(action, data.draw)
    assert parse_action_line(line, OBJECTS) == action


@settings(max_examples=200, deadline=None)
@given(actions())
def test_canonical_line_round_trips(action):
    assert parse_action_line(format_action(action), OBJECTS) == action


@settings(max_examples=200, deadline=None)
@given(st.text(max_size=60))
def test_arbitrary_text_never_raises_and_a_failure_has_a_reason(text):
    parsed = parse_action_line(text, OBJECTS)
    if not isinstance(parsed, Action):
        assert parsed.reason


@pytest.mark.parametrize(
    "line, reason",
    [
        ("pick(bowl_1, bowl_2)", "pick takes 1 argument"),
        ("place(bowl_1, minifridge_1, 10)", "place takes 4 argument"),
        ("open()", "open takes 1 argument"),
        ("pick(bowl_9)", "unknown object 'bowl_9'"),
        ("place(bowl_1, fridge_9, 1, 2)", "unknown object 'fridge_9'"),
        ("place(bowl_1, minifridge_1, 1001, 2)", "u out of range"),
        ("place(bowl_1, minifridge_1, 5, -1)", "v out of range"),
        ("place(bowl_1, minifridge_1, left, 2)", "u must be a number"),
        ("place(bowl_1, bowl_1, 1, 2)", "on or in itself"),
        ("close(minifridge_1)", "unknown action 'close'"),
        ("I will now pick the bowl", "not an action"),
    ],
)
def test_bad_lines_are_rejected_with_their_reason(line, reason):
    parsed = parse_action_line(line, OBJECTS)
    assert not isinstance(parsed, Action)
    assert reason in parsed.reason
    assert parsed.line == line


def test_ops_outside_the_allowed_set_are_rejected():
    parsed = parse_action_line("open(minifridge_1)", OBJECTS, allowed_ops=["pick", "place"])
    assert not isinstance(parsed, Action) and "not allowed" in parsed.reason


def test_names_take_the_canonical_spelling_from_the_object_list():
    assert parse_action_line("PICK(Zucchini_1)", OBJECTS) == Action(op="pick", object="zucchini_1")


step_texts = st.text(alphabet=st.characters(whitelist_categories=("L", "N"), whitelist_characters=" ,.'"), max_size=80)


@settings(max_examples=150, deadline=None)
@given(
    st.lists(st.tuples(step_texts, st.booleans()), min_size=1, max_size=6),
    st.lists(actions(), min_size=1, max_size=8),
    st.sampled_from(["apivot", "text"]),
    st.integers(min_value=1, max_value=16),
)
def test_rendered_traces_parse_back_to_their_steps_and_plan(steps, plan, style, k):
    ref = [ReferenceStep(text=" ".join(t.split()) or "ok", visual_thought=vt) for t, vt in steps]
    # "Step 3:" inside a step's own text would legitimately start a new step; the alphabet above has no colon.
    trace = render_trace(ref, plan, style=style, k=k)
    out = parse_output(trace, OBJECTS, style=style)
    assert out.actions == plan
    assert out.invalid_actions == []
    assert [s.text for s in out.steps] == [r.text for r in ref]
    expect_vt = [r.visual_thought and style == "apivot" for r in ref]
    assert [s.visual_thought for s in out.steps] == expect_vt
    assert out.visual_thoughts == sum(expect_vt)
    if style == "apivot":
        assert trace.count(visual_thought_span(k)) == sum(expect_vt)


def test_apivot_output_without_answer_is_one_invalid_entry():
    out = parse_output("<think>Step 1: I open the fridge.", OBJECTS, style="apivot")
    assert out.actions == [] and len(out.invalid_actions) == 1
    assert "<answer>" in out.invalid_actions[0].reason
    assert [s.text for s in out.steps] == ["I open the fridge."]


def test_truncated_answer_keeps_the_complete_lines():
    out = parse_output("<think>Step 1: go</think><answer>\nopen(minifridge_1)\npick(bowl_1", OBJECTS)
    assert out.actions == [Action(op="open", object="minifridge_1")]
    assert [i.line for i in out.invalid_actions] == ["pick(bowl_1"]


def test_text_style_takes_the_last_answer_line():
    text = "Step 1: The answer: is not here.\nAnswer:\npick(bowl_1)\n\nplace(bowl_1, minifridge_1, 500, 500)\n"
    out = parse_output(text, OBJECTS, style="text")
    assert [format_action(a) for a in out.actions] == ["pick(bowl_1)", "place(bowl_1, minifridge_1, 500, 500)"]
    assert parse_output("Step 1: no plan", OBJECTS, style="text").invalid_actions[0].reason.startswith("no 'Answer:'")
