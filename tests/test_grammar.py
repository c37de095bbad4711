"""The trace and action grammar: what parses, what is rejected and why, and that rendering round-trips."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from apivot_client.models import Action
from planner.grammar import (
    ReferenceStep,
    format_action,
    format_actions_for_prompt,
    parse_action_line,
    parse_answer,
    parse_output,
    render_trace,
    settled_length,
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
    assert out.invalid_actions[0].line == ""  # no line of the output is the culprit
    assert out.invalid_actions[0].reason == "no <answer> section in the output"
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


# -- the edges of split_output / parse_output (each pins one decision of the parser) ------------------------------


def test_apivot_output_without_think_open_starts_its_reasoning_at_the_beginning():
    out = parse_output("Step 1: go.</think><answer>\npick(bowl_1)\n</answer>", OBJECTS)
    assert out.reasoning == "Step 1: go." and [s.text for s in out.steps] == ["go."]
    assert out.actions == [Action(op="pick", object="bowl_1")]


def test_apivot_output_without_think_close_ends_its_reasoning_at_the_answer():
    out = parse_output("<think>Step 1: go.<answer>\npick(bowl_1)\n</answer>", OBJECTS)
    assert out.reasoning == "Step 1: go." and out.answer == "\npick(bowl_1)\n"
    assert out.actions == [Action(op="pick", object="bowl_1")]


def test_apivot_output_that_is_only_an_answer():
    out = parse_output("<answer>\nopen(minifridge_1)\n</answer>", OBJECTS)
    assert out.reasoning == "" and out.steps == [] and out.answer == "\nopen(minifridge_1)\n"
    assert out.actions == [Action(op="open", object="minifridge_1")] and out.invalid_actions == []


def test_an_empty_answer_has_no_actions_and_no_invalid_lines():
    out = parse_output("<think>Step 1: nothing to do.</think><answer></answer>", OBJECTS)
    assert out.answer == "" and out.actions == [] and out.invalid_actions == []


def test_answer_tags_inside_the_reasoning_before_think_do_not_count():
    # The answer is looked for after <think>: an <answer> before it is text of the prompt echo, not the answer.
    out = parse_output("<answer>x</answer><think>Step 1: go.</think>", OBJECTS)
    assert out.answer is None and out.reasoning == "Step 1: go."
    assert "<answer> section" in out.invalid_actions[0].reason


def test_text_after_the_answer_close_is_ignored():
    out = parse_output("<think></think><answer>\npick(bowl_1)\n</answer>\npick(bowl_2)", OBJECTS)
    assert out.actions == [Action(op="pick", object="bowl_1")] and out.invalid_actions == []


def test_a_model_that_repeats_its_tags_is_read_up_to_the_first_of_each():
    # A looping model writes the whole trace twice: the first reasoning and the first answer are the output.
    text = ("<think>Step 1: a</think><answer>\npick(bowl_1)\n</answer>"
            "<think>Step 1: b</think><answer>\npick(bowl_2)\n</answer>")
    out = parse_output(text, OBJECTS)
    assert out.reasoning == "Step 1: a" and out.answer == "\npick(bowl_1)\n"
    assert out.actions == [Action(op="pick", object="bowl_1")]


def test_an_answer_with_two_closes_ends_at_the_first():
    out = parse_output("<think></think><answer>\npick(bowl_1)\n</answer>\npick(bowl_2)\n</answer>", OBJECTS)
    assert out.answer == "\npick(bowl_1)\n"


def test_a_think_close_before_the_think_open_does_not_end_the_reasoning():
    out = parse_output("x</think><think>Step 1: go.</think><answer>\npick(bowl_1)\n</answer>", OBJECTS)
    assert out.reasoning == "Step 1: go." and [s.text for s in out.steps] == ["go."]


def test_an_output_that_opens_with_the_think_close_has_empty_reasoning():
    out = parse_output("</think><answer>\npick(bowl_1)\n</answer>", OBJECTS)
    assert out.reasoning == "" and out.steps == []
    assert out.actions == [Action(op="pick", object="bowl_1")]


def test_visual_thoughts_are_counted_in_the_reasoning_only():
    vt = visual_thought_span(2)
    out = parse_output(f"<think>Step 1: a {vt} Step 2: b {vt}</think><answer>\n{vt}\n</answer>", OBJECTS)
    assert out.visual_thoughts == 2 and [s.visual_thought for s in out.steps] == [True, True]
    assert [s.text for s in out.steps] == ["a", "b"]


def test_steps_are_numbered_in_order_whatever_the_model_wrote():
    out = parse_output("<think>Step 3: a Step 3: b step 7 : c</think><answer>\n</answer>", OBJECTS)
    assert [(s.index, s.text) for s in out.steps] == [(1, "a"), (2, "b"), (3, "c")]


def test_text_before_the_first_step_is_not_a_step():
    out = parse_output("<think>I look. Step 1: go.</think><answer>\n</answer>", OBJECTS)
    assert [s.text for s in out.steps] == ["go."]


def test_text_style_answer_line_variants():
    for line in ["Answer:", "answer :", "**Answer:**", "## Answer:", "  ANSWER:  "]:
        out = parse_output(f"Step 1: go.\n{line}\npick(bowl_1)", OBJECTS, style="text")
        assert out.actions == [Action(op="pick", object="bowl_1")], line
        assert out.reasoning == "Step 1: go.\n"


def test_text_style_answer_at_position_zero():
    out = parse_output("Answer:\npick(bowl_1)", OBJECTS, style="text")
    assert out.reasoning == "" and out.actions == [Action(op="pick", object="bowl_1")]


@pytest.mark.parametrize(
    "line",
    ["`pick(bowl_1)`", "``pick(bowl_1)``", "- `pick(bowl_1)`", "1. `pick(bowl_1)`", "  pick ( bowl_1 ) ."],
)
def test_backtick_wrapped_and_bulleted_lines_parse(line):
    assert parse_action_line(line, OBJECTS) == Action(op="pick", object="bowl_1")


@pytest.mark.parametrize(
    "line, expected",
    [
        ("place(`bowl_1`, 'minifridge_1', 1.5, .5)", Action(op="place", object="bowl_1", target="minifridge_1",
                                                          point=(1.5, 0.5))),
        ("place(bowl_1, minifridge_1, +0, 1000)", Action(op="place", object="bowl_1", target="minifridge_1",
                                                       point=(0.0, 1000.0))),
        ("place(bowl_1, minifridge_1, [0, 1000.])", Action(op="place", object="bowl_1", target="minifridge_1",
                                                         point=(0.0, 1000.0))),
    ],
)
def test_place_coordinates_at_the_edges(line, expected):
    assert parse_action_line(line, OBJECTS) == expected


@pytest.mark.parametrize(
    "line, reason",
    [
        ("place(bowl_1, minifridge_1, 1e3, 2)", "u must be a number"),
        ("place(bowl_1, minifridge_1, 2, nan)", "v must be a number"),
        ("place(bowl_1, minifridge_1, 1000.01, 2)", "u out of range [0, 1000]: 1000.01"),
        ("place(bowl_1, minifridge_1, 2, -0.5)", "v out of range [0, 1000]: -0.5"),
        ("pick()", "pick takes 1 argument(s) as pick(obj), got 0"),
        ("place(bowl_1)", "place takes 4 argument(s) as place(obj, target, u, v), got 1"),
        ("open(minifridge_1", "not an action: expected op(arguments)"),
        ("(bowl_1)", "not an action"),
        ("9pick(bowl_1)", "not an action"),
        ("Fly(bowl_1)", "unknown action 'Fly'; known: open, pick, place"),
        ("place(fridge_9, bowl_1, 1, 2)", "unknown object 'fridge_9': not in the scene's object list"),
    ],
)
def test_more_lines_rejected_with_their_exact_reason(line, reason):
    parsed = parse_action_line(line, OBJECTS)
    assert not isinstance(parsed, Action) and reason in parsed.reason, parsed


def test_allowed_ops_reach_every_line_through_parse_answer_and_parse_output():
    answer = "open(minifridge_1)\n\n  \npick(bowl_1)\nplace(bowl_1, minifridge_1, 1, 2)\n"
    actions, invalid = parse_answer(answer, OBJECTS, allowed_ops=["pick"])
    assert actions == [Action(op="pick", object="bowl_1")]
    assert [i.line for i in invalid] == ["open(minifridge_1)", "place(bowl_1, minifridge_1, 1, 2)"]
    assert all("allowed: pick" in i.reason for i in invalid)
    out = parse_output(f"<think></think><answer>{answer}</answer>", OBJECTS, allowed_ops=("open", "place"))
    assert [a.op for a in out.actions] == ["open", "place"] and [i.line for i in out.invalid_actions] == ["pick(bowl_1)"]
    assert parse_answer(answer, OBJECTS) == (parse_output(f"<answer>{answer}</answer>", OBJECTS).actions, [])


def test_parse_answer_takes_objects_as_any_iterable():
    actions, _ = parse_answer("pick(bowl_1)\npick(bowl_2)", iter(OBJECTS))
    assert [a.object for a in actions] == ["bowl_1", "bowl_2"]  # the iterator is read once, for every line


def test_the_round_trip_numbers_steps_and_places_visual_thoughts_after_their_text():
    plan = [Action(op="pick", object="bowl_1")]
    steps = [ReferenceStep("look", True), ReferenceStep("grab", False)]
    apivot = render_trace(steps, plan, style="apivot", k=2)
    assert apivot == ("<think>Step 1: look " + visual_thought_span(2) + " Step 2: grab</think><answer>\n"
                      "pick(bowl_1)\n</answer>")
    assert render_trace(steps, plan, style="text") == "Step 1: look\nStep 2: grab\nAnswer:\npick(bowl_1)"
    assert render_trace([ReferenceStep("  padded  ", False)], plan, style="text").startswith("Step 1: padded\n")
    assert visual_thought_span(3) == "<|vt_start|>" + "<|vt_pad|>" * 3 + "<|vt_end|>"


def test_the_prompt_lists_the_signatures_of_the_offered_ops():
    assert format_actions_for_prompt() == "open(obj), pick(obj), place(obj, target, u, v)"
    assert format_actions_for_prompt(["place", "pick"]) == "place(obj, target, u, v), pick(obj)"


def test_a_reference_visual_thought_has_sixteen_pads_unless_told():
    trace = render_trace([ReferenceStep("look", True)], [], style="apivot")
    assert trace.count("<|vt_pad|>") == 16 and visual_thought_span(16) in trace


@pytest.mark.parametrize("text, settled", [
    ("Pick it. Step 1", len("Pick it. ")), ("Pick it. Step 1:", len("Pick it. Step 1:")), ("a St", 2),
    ("a step 12 ", 2), ("steps", 4), ("step by step.", 13), ("S", 0), ("", 0), ("done.", 5), ("Step\n3", 0),
])
def test_settled_length_holds_back_a_step_marker_being_written(text, settled):
    assert settled_length(text) == settled
