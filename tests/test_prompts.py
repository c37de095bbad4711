"""The seed's prompts: filled from request fields, and read back to the same fields."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from apivot_client.models import SceneObject
from planner.prompts import (PromptParseError, build_prompt, occupants_by_target, parse_prompt, restatement,
                             restatement_completion)

names = st.from_regex(r"[a-z]{2,9}_[0-9]{1,2}", fullmatch=True)
points = st.tuples(st.integers(0, 1000), st.integers(0, 1000))
facts = st.from_regex(r"[a-z]{2,9}_[0-9] (door is (open|closed)|is inside [a-z]{2,9}_[0-9]|is held)", fullmatch=True)


@settings(max_examples=80, deadline=None)
@given(
    st.sampled_from(["apivot", "text"]),
    st.sampled_from(["seed", "compact"]),
    st.text(alphabet=st.characters(blacklist_categories=("Cs", "Cc")), min_size=1, max_size=80).map(str.strip).filter(bool),
    st.dictionaries(names, points, min_size=1, max_size=8),
    st.lists(facts, max_size=5),
    st.integers(1, 4),
    st.sampled_from([None, ["pick", "place"], ["open", "pick", "place"], ["place"]]),
)
def test_parse_prompt_inverts_build_prompt(style, template, goal, objects, constraints, n_arms, actions):
    scene = [SceneObject(name=n, point=p) for n, p in objects.items()]
    text = build_prompt(style, goal=goal, objects=scene, constraints=constraints, n_arms=n_arms, actions=actions,
                        template=template)
    fields = parse_prompt(text)
    assert (fields["style"], fields["template"]) == (style, template)
    assert fields["goal"] == goal
    assert [(o["name"], (int(o["point"][0]), int(o["point"][1]))) for o in fields["objects"]] == list(objects.items())
    assert fields["constraints"] == constraints
    assert int(fields["n_arms"]) == n_arms
    assert fields["actions"] == (actions or ["open", "pick", "place"])


def test_text_that_is_not_a_template_is_a_prompt_parse_error():
    with pytest.raises(PromptParseError):
        parse_prompt("Please plan something for me.")
    with pytest.raises(PromptParseError, match="object line"):
        broken = build_prompt("apivot", goal="g", objects=[SceneObject(name="bowl_1", point=(1, 2))])
        parse_prompt(broken.replace("bowl_1: [1, 2]", "bowl_1 at 1, 2"))


def test_a_targets_occupants_are_what_the_facts_put_in_or_on_it_in_the_lists_order():
    scene = [SceneObject(name=n, point=p) for n, p in
             [("minifridge_1", (700.4, 300.6)), ("jar_1", (710, 320)), ("bowl_1", (120, 640)), ("box_1", (690.5, 280))]]
    facts = ["minifridge_1 door is open", "box_1 is inside minifridge_1", "bowl_1 is on counter_1",
             "jar_1 is on minifridge_1", "plate_9 is inside minifridge_1", "the fridge is cold", "bowl_1 is held"]
    by_target = occupants_by_target(scene, facts)
    assert by_target["minifridge_1"] == [("jar_1", (710, 320)), ("box_1", (690, 280))]
    assert by_target["counter_1"] == [("bowl_1", (120, 640))]
    assert by_target.get("bowl_1", []) == []
    # The runtime writes what follows the bracket; the restatement is the object list's own format, then a full stop.
    held = by_target["minifridge_1"]
    assert restatement_completion((700, 301), held) == "700, 301], holding jar_1: [710, 320], box_1: [690, 280]"
    assert restatement("minifridge_1", (700, 301), []) == "Target minifridge_1: [700, 301], holding nothing."
    assert restatement("minifridge_1", (700, 301)) == "Target minifridge_1: [700, 301]."
