"""Reading a trace step's constraint type back from its words (seed Fig. 7)."""

from __future__ import annotations

import json

import pytest

from apivot_client.task_language import parse_goal
from sim_harness.datagen.demonstrate import DemonstrationTask, demonstrate
from sim_harness.datagen.expand import StepView, TemplateExpander
from sim_harness.datagen.records import DemonstrationRecord
from sim_harness.evaluation.constraint_types import UNCLASSIFIED, constraint_type


@pytest.mark.parametrize(
    "text, expected",
    [  # the seed's own example step, and the prompt's key-constraint vocabulary
        ("I need to determine whether the container still has enough space for the remaining goal objects. The key "
         "constraint is preserving sufficient free space for future placements.", "future_geometric_feasibility"),
        ("I place bowl_1 in minifridge_1. The key constraint is spatial capacity.", "current_geometric"),
        ("I open minifridge_1. The key constraint is object accessibility.", "symbolic_precondition"),
        ("I pick up tomato_1. The key constraint is ordering dependencies.", "symbolic_precondition"),
        ("I put tomato_1 into braiser_1. The key constraint is none.", "unconstrained"),
        # The key-constraint sentence decides, whatever else the step mentions.
        ("The door is open and nothing is in the way. The key constraint is the room left for the remaining bowls.",
         "future_geometric_feasibility"),
        ("I pick up bowl_1.", UNCLASSIFIED),
    ],
)
def test_key_constraint_sentences(text, expected):
    assert constraint_type(text) == expected


@pytest.mark.slow  # about 20 s on 2 cores (a small dataset generated); make test stays under 10 min
def test_every_expanded_reference_step_reads_back_as_its_annotated_type(tmp_path):
    # The datasets' deterministic expander writes the traces a planner learns to write; whatever phrasing it
    # draws, the evaluator must read the step's annotated constraint type back from the words alone.
    seen = set()
    for suite, index in [("containment/complex", 0), ("sorting/id", 1), ("storing_leftovers/id", 0),
                         ("containment/id", 1)]:
        line = demonstrate(DemonstrationTask(suite=suite, index=index, seed=0, image_size=64, mid_episode=False,
                                             out=str(tmp_path)))
        demo = DemonstrationRecord.model_validate(json.loads(line))
        goal = parse_goal(demo.goal)
        for seed in range(3):
            for style in ("apivot", "text"):
                views = [StepView(subgoal=s, visual_thought=bool((seed + j) % 2)) for j, s in enumerate(demo.subgoals)]
                texts = TemplateExpander(seed=seed).expand(f"{suite}-{index}", goal, views, style)
                for subgoal, text in zip(demo.subgoals, texts):
                    assert constraint_type(text) == subgoal.constraint_type, text
                    seen.add(subgoal.constraint_type)
    assert seen == {"symbolic_precondition", "current_geometric", "future_geometric_feasibility", "unconstrained"}
