"""Dataset generation against the real harness: every example's plan replays to success from its own start state,
its images are the observations it claims, every trace parses back to its plan, generation is deterministic and
resumable, variants reuse the simulation, and the annotations type a constructed tight scene correctly."""

from __future__ import annotations

import io
import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from planner.grammar import parse_output
from sim_harness.datagen.dataset import (
    DEMONSTRATIONS,
    EXAMPLES,
    IMAGES,
    STATS,
    DatasetError,
    VariantConfig,
    read_demonstrations,
    write_variant,
)
from sim_harness.datagen.examples import parse_line
from sim_harness.datagen.generate import GenerationConfig, generate
from sim_harness.datagen.modality import ModalityPolicy
from sim_harness.datagen.records import DemonstrationRecord, ExampleRecord, ExampleStep, example_features
from sim_harness.datagen.skeleton import PlacementMetrics
from sim_harness.env import KitchenEnv
from sim_harness.suites import make_instance
from training.data import DataError, Restatement, restatement_of

SUITE = "containment/train"
N = 12
REPO = Path(__file__).resolve().parents[1]


def examples_of(folder: Path) -> list[ExampleRecord]:
    return [ExampleRecord.model_validate_json(line) for line in (folder / EXAMPLES).read_text().splitlines()]


def demos_of(folder: Path) -> dict[int, DemonstrationRecord]:
    return {d.index: d for d in read_demonstrations(folder) if isinstance(d, DemonstrationRecord)}


def png(folder: Path, relative: str) -> np.ndarray:
    return np.asarray(Image.open(folder / relative).convert("RGB"))


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("datagen") / "contain"
    generate(GenerationConfig(suite=SUITE, n=N, seed=0, workers=1), out, progress=False)
    return out


def test_the_folder_holds_n_examples_with_stats(dataset):
    examples = examples_of(dataset)
    stats = json.loads((dataset / STATS).read_text())
    assert len(examples) == N == stats["n_examples"]
    assert len({e.id for e in examples}) == N
    assert stats["modality"]["strategy"] == "adaptive" and stats["modality"]["target_share"] == 0.75
    assert 0.0 <= stats["visual_thought_share"] <= 1.0 and stats["modality"]["threshold"] is not None
    assert stats["counts"]["examples_mid_episode"] > 0
    assert stats["counts"]["examples_starting_with_a_held_object"] > 0  # states right after a pick are covered
    assert stats["trace_tokens"]["mean"] > 0 and stats["trace_tokens"]["counted_with"]
    assert sum(stats["counts"]["steps_by_constraint_type"].values()) == stats["n_steps"]


def test_every_plan_replays_to_success_from_its_start_and_the_images_are_its_observations(dataset):
    demos = demos_of(dataset)
    for ex in examples_of(dataset):
        demo = demos[ex.index]
        with KitchenEnv(make_instance(ex.suite, ex.index, ex.seed), image_size=448) as env:
            for line in demo.plan[: ex.t]:
                assert env.step(parse_line(line, env.names)).ok
            obs = env.observe()
            assert [o.name for o in obs.objects] == [o.name for o in ex.objects]
            assert obs.constraints == ex.constraints
            assert np.array_equal(obs.rgb, png(dataset, ex.image)), f"{ex.id}: the start image is not the start state"
            actions = iter(ex.plan)
            for step in ex.steps:
                for line in step.actions:
                    assert line == next(actions)
                    result = env.step(parse_line(line, [o.name for o in ex.objects]))
                    assert result.ok, f"{ex.id}: {line} failed: {result.reason}"
                if ex.t == 0:  # every subgoal appears in some t = 0 example; check its future image there
                    assert np.array_equal(env.observe().rgb, png(dataset, step.future_image)), f"{ex.id}: {step}"
            assert next(actions, None) is None
            assert env.success(), ex.id


def test_every_trace_parses_and_its_answer_equals_the_plan(dataset):
    for ex in examples_of(dataset):
        names = [o.name for o in ex.objects]
        parsed = parse_output(ex.trace, names, style=ex.style)
        assert not parsed.invalid_actions
        assert parsed.actions == [parse_line(line, names) for line in ex.plan]
        assert [s.visual_thought for s in parsed.steps] == [s.modality == "visual_thought" for s in ex.steps]
        assert parsed.visual_thoughts == sum(s.modality == "visual_thought" for s in ex.steps)
        assert ex.trace.count("<|vt_pad|>") == 16 * parsed.visual_thoughts
        for step in ex.steps:
            assert Image.open(dataset / step.future_image).size == (448, 448)
        assert Image.open(dataset / ex.image).size == (448, 448)


def test_it_loads_with_the_datasets_json_loader_alone_and_with_another_family(dataset, tmp_path):
    import datasets

    loaded = datasets.load_dataset("json", data_files=str(dataset / EXAMPLES), split="train")
    assert loaded.num_rows == N
    row = loaded[0]
    assert {"id", "goal", "objects", "constraints", "n_arms", "image", "trace", "plan", "steps"} <= set(row)
    assert {"purpose", "constraint_type", "tightness", "modality", "future_image"} <= set(row["steps"][0])

    features = example_features()
    assert set(features) == set(ExampleRecord.model_fields)
    assert set(features["steps"].feature) == set(ExampleStep.model_fields)
    assert set(features["steps"].feature["metrics"]) == set(PlacementMetrics.model_fields)
    sorting = tmp_path / "sorting"
    generate(GenerationConfig(suite="sorting/train", n=3, seed=0, workers=1, image_size=64), sorting, progress=False)
    both = datasets.load_dataset("json", data_files=[str(sorting / EXAMPLES), str(dataset / EXAMPLES)],
                                 features=features, split="train")
    assert both.num_rows == N + 3
    assert both[0]["sorting_regime"] in ("both_valid", "one_valid") and both[N + 2]["sorting_regime"] is None


def stats_without_code(folder: Path) -> dict:
    """The stats less which code wrote them (the work tree is shared and may change between two runs)."""
    return {k: v for k, v in json.loads((folder / STATS).read_text()).items() if k != "code"}


def test_generation_is_deterministic_whatever_the_worker_count(dataset, tmp_path):
    again = tmp_path / "again"
    generate(GenerationConfig(suite=SUITE, n=N, seed=0, workers=2), again, progress=False)
    for name in (DEMONSTRATIONS, EXAMPLES):
        assert (again / name).read_bytes() == (dataset / name).read_bytes(), name
    assert stats_without_code(again) == stats_without_code(dataset)
    images = sorted(p.relative_to(dataset) for p in (dataset / IMAGES).rglob("*.png"))
    assert images == sorted(p.relative_to(again) for p in (again / IMAGES).rglob("*.png"))
    assert all((again / p).read_bytes() == (dataset / p).read_bytes() for p in images)


def test_an_interrupted_run_never_looks_finished_and_resumes_to_the_same_set(dataset, tmp_path):
    out = tmp_path / "interrupted"
    cmd = [sys.executable, "-m", "sim_harness", "datagen", "--suite", SUITE, "--n", str(N), "--workers", "1",
           "--out", str(out), "--no-progress"]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.time() + 120
        while not ((out / DEMONSTRATIONS).exists() and (out / DEMONSTRATIONS).read_bytes().count(b"\n") >= 1):
            assert proc.poll() is None, proc.stderr.read().decode()
            assert time.time() < deadline, "no demonstration was written"
            time.sleep(0.05)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    assert not (out / STATS).exists() and not (out / EXAMPLES).exists()
    with open(out / DEMONSTRATIONS, "ab") as f:  # and the write in flight was torn half-way
        f.write(b'{"status": "ok", "index": 9, "sui')
    generate(GenerationConfig(suite=SUITE, n=N, seed=0, workers=1), out, progress=False)
    for name in (DEMONSTRATIONS, EXAMPLES):
        assert (out / name).read_bytes() == (dataset / name).read_bytes(), name
    assert stats_without_code(out) == stats_without_code(dataset)


def test_resuming_with_other_settings_is_refused(dataset, tmp_path):
    with pytest.raises(DatasetError, match="seed: folder has 0, asked 1"):
        generate(GenerationConfig(suite=SUITE, n=N, seed=1, workers=1), dataset, progress=False)
    with pytest.raises(DatasetError, match=rf"holds \d+ examples, fewer than the {N + 50} asked for"):
        write_variant(dataset, tmp_path / "more", VariantConfig(), n=N + 50)
    (tmp_path / "file").write_text("")
    with pytest.raises(DatasetError, match="is not a folder"):
        generate(GenerationConfig(suite=SUITE, n=N, seed=0, workers=1), tmp_path / "file", progress=False)
    result = subprocess.run(
        [sys.executable, "-m", "sim_harness", "datagen", "variant", "--src", str(tmp_path), "--out", str(tmp_path / "v")],
        cwd=REPO, capture_output=True, text=True,
    )
    assert result.returncode == 2 and "not a generated dataset folder" in result.stderr


@pytest.mark.parametrize("options, message", [
    (["--modality", "random", "--share", "0"], "--share applies to --modality adaptive, not random (it would be ignored)"),
    (["--p", "0.5"], "--p applies to --modality random, not adaptive"),
    (["--modality", "always", "--threshold", "0.2", "--seed", "3"],
     "--threshold applies to --modality adaptive, --seed applies to --modality random, not always"),
])
def test_a_modality_option_given_with_another_modality_is_refused(dataset, tmp_path, options, message):
    result = subprocess.run(
        [sys.executable, "-m", "sim_harness", "datagen", "variant", "--src", str(dataset), "--out", str(tmp_path / "v"),
         *options], cwd=REPO, capture_output=True, text=True,
    )
    assert result.returncode == 2 and message in result.stderr, result.stderr
    assert not (tmp_path / "v").exists()


def test_variants_are_written_from_the_same_simulation(dataset, tmp_path):
    always = write_variant(dataset, tmp_path / "always", VariantConfig(modality=ModalityPolicy("always")))
    text = write_variant(dataset, tmp_path / "text", VariantConfig(modality=ModalityPolicy("text")))
    rand = write_variant(dataset, tmp_path / "random", VariantConfig(modality=ModalityPolicy("random", p=0.5)))
    fixed = write_variant(dataset, tmp_path / "fixed", VariantConfig(modality=ModalityPolicy("adaptive", threshold=0.0)))
    assert always["visual_thought_share"] == 1.0 and text["visual_thought_share"] == 0.0
    assert 0.0 < rand["visual_thought_share"] < 1.0 and rand["modality"]["p"] == 0.5
    by_type = always["counts"]["steps_by_constraint_type"]
    text_only = by_type.get("symbolic_precondition", 0) + by_type.get("unconstrained", 0)
    assert fixed["visual_thought_share"] == pytest.approx(1 - text_only / fixed["n_steps"], abs=1e-4)
    assert (tmp_path / "always" / IMAGES).is_symlink()
    source = examples_of(dataset)
    for folder, style in (("always", "apivot"), ("text", "text"), ("random", "apivot")):
        examples = examples_of(tmp_path / folder)
        assert [e.id for e in examples] == [e.id for e in source]
        assert [e.plan for e in examples] == [e.plan for e in source]
        for ex in examples:
            assert ex.style == style
            assert Image.open(tmp_path / folder / ex.image).size == (448, 448)  # through the link
            names = [o.name for o in ex.objects]
            assert parse_output(ex.trace, names, style=style).actions == [parse_line(line, names) for line in ex.plan]
            if style == "text":
                assert "<think>" not in ex.trace and "\nAnswer:\n" in ex.trace
    # A variant of a variant, and the refusal to overwrite a generated folder's own files.
    write_variant(tmp_path / "always", tmp_path / "again", VariantConfig(modality=ModalityPolicy("text")))
    assert (tmp_path / "again" / EXAMPLES).read_bytes() == (tmp_path / "text" / EXAMPLES).read_bytes()
    with pytest.raises(DatasetError, match="is not a link"):
        write_variant(tmp_path / "always", dataset, VariantConfig())


def test_restated_points_are_the_targets_listed_points_and_change_nothing_else(dataset, tmp_path):
    plain = write_variant(dataset, tmp_path / "plain", VariantConfig(modality=ModalityPolicy("text")))
    stats = write_variant(dataset, tmp_path / "restated", VariantConfig(modality=ModalityPolicy("text"),
                                                                          restate_points=True))
    assert stats["modality"]["restate_points"] is True and plain["modality"]["restate_points"] is False
    restated_steps = 0
    for before, after in zip(examples_of(tmp_path / "plain"), examples_of(tmp_path / "restated"), strict=True):
        assert (after.id, after.plan, after.steps) == (before.id, before.plan, before.steps)
        listed = {o.name: o.point for o in after.objects}
        sentences = [f" Target {s.target}: [{round(listed[s.target][0])}, {round(listed[s.target][1])}]."
                     for s in after.steps if s.target in listed]
        trace, at = after.trace, 0
        for sentence in sentences:  # in step order
            at = trace.index(sentence, at)
            trace = trace[:at] + trace[at + len(sentence):]
        assert trace == before.trace
        names = [o.name for o in after.objects]
        assert parse_output(after.trace, names, style="text").actions == [parse_line(x, names) for x in after.plan]
        restated_steps += len(sentences)
    assert restated_steps > 0
    # What a checkpoint trained on them will say in planner.json; a stage mixing the two is refused by name.
    assert restatement_of([tmp_path / "restated"]) == Restatement(points=True)
    assert restatement_of([tmp_path / "plain", dataset]) == Restatement()
    with pytest.raises(DataError, match=r"made with --restate-points \(.*restated\) and without it \(.*plain\)"):
        restatement_of([tmp_path / "restated", tmp_path / "plain"])


def test_restated_occupants_go_on_with_what_the_start_states_facts_put_in_the_target(dataset, tmp_path):
    with pytest.raises(ValueError, match="pass --restate-points too"):
        VariantConfig(restate_occupants=True)
    points = write_variant(dataset, tmp_path / "points", VariantConfig(restate_points=True))
    stats = write_variant(dataset, tmp_path / "occupants", VariantConfig(restate_points=True, restate_occupants=True))
    assert stats["modality"]["restate_occupants"] is True and points["modality"]["restate_occupants"] is False
    held_steps = 0
    for before, after in zip(examples_of(tmp_path / "points"), examples_of(tmp_path / "occupants"), strict=True):
        listed = {o.name: (round(o.point[0]), round(o.point[1])) for o in after.objects}
        trace = after.trace
        for target in dict.fromkeys(s.target for s in after.steps if s.target in listed):
            inside = [f.split(" is ")[0] for f in after.constraints
                      if f.endswith(f" is inside {target}") or f.endswith(f" is on {target}")]
            held = ", ".join(f"{n}: [{listed[n][0]}, {listed[n][1]}]" for n in listed if n in inside) or "nothing"
            sentence = f"Target {target}: [{listed[target][0]}, {listed[target][1]}]"
            assert f"{sentence}, holding {held}." in trace
            trace = trace.replace(f"{sentence}, holding {held}.", f"{sentence}.")
            held_steps += held != "nothing"
        assert trace == before.trace
    assert held_steps > 0
    assert restatement_of([tmp_path / "occupants"]) == Restatement(points=True, occupants=True)
    with pytest.raises(DataError, match=r"made with --restate-occupants \(.*occupants\) and without it \(.*points\)"):
        restatement_of([tmp_path / "occupants", tmp_path / "points"])


@pytest.mark.slow
def test_the_adaptive_share_lands_within_three_points_on_200_examples(tmp_path):
    # The same pipeline at 64 px: the annotations and thresholds do not depend on the image size.
    out = tmp_path / "share"
    generate(GenerationConfig(suite=SUITE, n=200, seed=3, workers=2, image_size=64), out, progress=False)
    for share in (0.75, 0.5, 0.25):
        stats = write_variant(out, out, VariantConfig(modality=ModalityPolicy("adaptive", share=share)))
        assert stats["n_examples"] == 200
        # Only steps whose text names a constraint can carry a thought: the share is capped at their fraction.
        by_type = stats["counts"]["steps_by_constraint_type"]
        constrained = 1 - (by_type.get("symbolic_precondition", 0) + by_type.get("unconstrained", 0)) / stats["n_steps"]
        assert abs(stats["visual_thought_share"] - min(share, constrained)) <= 0.03, stats["modality"]
        assert stats["modality"]["target_share"] == share and stats["modality"]["threshold"] is not None
        assert stats["visual_thought_share_by_constraint_type"]["symbolic_precondition"] == 0.0


# ----------------------------------------------------------------------------------------------------------------
# A constructed tight scene


def tight_scene(door_open: bool):
    """A big bowl on the counter and a fridge whose interior is filled with low boxes except for one square barely
    larger than the bowl."""
    from apivot_client.task_language import Goal
    from sim_harness.scene import distractor, open_container
    from sim_harness.suites import hand_built

    base = make_instance(SUITE, 0, 0).scene
    bench = next(o for o in base.objects if o.category == "counter")
    fridge = next(o for o in base.objects if o.category == "minifridge")
    fridge = replace(fridge, door=replace(fridge.door, angle=fridge.door.open_angle if door_open else 0.0))
    fx, fy, fz, _ = fridge.pose
    it = fridge.interior
    x0, x1 = fx + it.center[0] - it.half[0], fx + it.center[0] + it.half[0]
    y0, y1 = fy + it.center[1] - it.half[1], fy + it.center[1] + it.half[1]
    radius, gap = 0.08, 0.19
    floor = fz + it.floor + 0.0005
    side = 1 if fy > 0 else -1
    # Keep the free square at the front of the fridge (towards the camera), on the side away from the hinge.
    fy0, fy1 = (y0, y0 + gap) if side > 0 else (y1 - gap, y1)
    back = distractor("box_1", "box", (x1 - x0 - gap - 0.004, y1 - y0 - 0.004, 0.04),
                      ((x0 + gap + x1) / 2, (y0 + y1) / 2, floor, 0.0), (0.6, 0.5, 0.3, 1.0), parent=fridge.name)
    ry0, ry1 = (fy1 + 0.002, y1 - 0.002) if side > 0 else (y0 + 0.002, fy0 - 0.002)
    front = distractor("box_2", "box", (gap - 0.004, ry1 - ry0, 0.04), ((x0 + x0 + gap) / 2, (ry0 + ry1) / 2, floor, 0.0),
                       (0.3, 0.5, 0.6, 1.0), parent=fridge.name)
    depth, width = bench.shapes[0].size[0] * 2, bench.shapes[0].size[1] * 2
    bowl = open_container("bowl_1", "bowl", radius, 0.06, (depth * 0.35, -side * width * 0.2, bench.pose[2] + 0.0005, 0.0),
                          (0.8, 0.3, 0.3, 1.0), parent=bench.name)
    scene = replace(base, objects=(bench, fridge, back, front, bowl))
    return hand_built(scene, Goal("containment", ("bowl_1",), region=fridge.name))


def test_a_constructed_tight_placement_is_geometric_and_opening_the_door_symbolic(tmp_path):
    from sim_harness.datagen.demonstrate import simulate

    demo = simulate(tight_scene(door_open=False), image_size=64, mid_episode=True, out=tmp_path)
    assert isinstance(demo, DemonstrationRecord), demo
    assert demo.plan[0] == "open(minifridge_1)"
    opening, placing = demo.subgoals
    assert (opening.kind, opening.constraint_type, opening.purpose) == ("open", "symbolic_precondition",
                                                                        "satisfy_precondition")
    assert placing.placement == "goal_placement" and placing.constraint_type == "current_geometric"
    assert placing.tightness > 0.6, placing.metrics
    assert placing.metrics.object_footprint == pytest.approx(0.16 * 0.16, rel=0.05)
    # Under the adaptive strategy the tight step gets a visual thought whatever the share; the door never does.
    from sim_harness.datagen.modality import assign

    types, tightness = [s.constraint_type for s in demo.subgoals], [s.tightness for s in demo.subgoals]
    assert assign(ModalityPolicy("adaptive"), "x", types, tightness, 0.5) == [False, True]
