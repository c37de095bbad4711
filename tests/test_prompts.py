"""The seed's prompts: filled from request fields, and read back to the same fields."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from apivot_client.models import SceneObject
from planner.prompts import PromptParseError, build_prompt, parse_prompt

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
