"""The run folder: durable appends, and resuming after an interruption without duplicates or lost episodes."""

from __future__ import annotations

import json

import pytest

from sim_harness.evaluation.records import EpisodeRecord, Manifest, StepRecord
from sim_harness.evaluation.runlog import (
    EPISODES, MANIFEST, STEPS, RunFolder, RunFolderError, read_episodes, read_steps,
)

KEYS = ("suite", "seed")


def manifest(**config):
    return Manifest(kind="expert", label="expert", config={"suite": "containment/id", "seed": 0, **config},
                    created="t0", updated="t0")


def episode(index, success=True, reason=None):
    return EpisodeRecord(index=index, episode_id=f"e{index}", suite="containment/id", family="containment",
                         split="id", seed=0, planner_seed=index, success=success, steps=2, planner_calls=2,
                         failed_steps=0, invalid_responses=0, failure_reason=reason, max_steps=8)


def steps(index, n=2):
    return [StepRecord(episode=index, episode_id=f"e{index}", step=s, executed_action=f"pick(bowl_{s})")
            for s in range(n)]


def test_resume_drops_torn_and_unfinished_records_and_keeps_finished_ones(tmp_path):
    with RunFolder(tmp_path) as run:
        assert run.open(manifest(), resume=False, result_keys=KEYS) == {}
        run.append(episode(0), steps(0))
        run.append(episode(1, success=False, reason="server_unavailable"), steps(1))  # not a result: rerun
        run.append(episode(2), steps(2))
    # An interruption: episode 3's steps were written but its episode line was torn mid-write.
    with open(tmp_path / STEPS, "a") as f:
        for s in steps(3):
            f.write(s.model_dump_json() + "\n")
    with open(tmp_path / EPISODES, "a") as f:
        f.write(episode(3).model_dump_json()[:25])

    with RunFolder(tmp_path) as run:
        finished = run.open(manifest(), resume=True, result_keys=KEYS)
        assert sorted(finished) == [0, 2]
        run.append(episode(1), steps(1))
        run.append(episode(3), steps(3))

    logged = read_episodes(tmp_path)
    assert sorted(e.index for e in logged) == [0, 1, 2, 3] and all(e.success for e in logged)
    by_episode = {}
    for s in read_steps(tmp_path):
        by_episode.setdefault(s.episode, []).append(s.step)
    assert by_episode == {0: [0, 1], 2: [0, 1], 1: [0, 1], 3: [0, 1]}  # no duplicates, no orphans
    for name in (STEPS, EPISODES):
        text = (tmp_path / name).read_text()
        assert text.endswith("\n") and all(json.loads(line) for line in text.splitlines())


def test_an_existing_run_is_not_overwritten_without_resume(tmp_path):
    with RunFolder(tmp_path) as run:
        run.open(manifest(), resume=False, result_keys=KEYS)
        run.append(episode(0), steps(0))
    with pytest.raises(RunFolderError, match="--resume"):
        with RunFolder(tmp_path) as run:
            run.open(manifest(), resume=False, result_keys=KEYS)
    assert [e.index for e in read_episodes(tmp_path)] == [0]


def test_resume_refuses_a_run_with_a_different_result_config(tmp_path):
    with RunFolder(tmp_path) as run:
        run.open(manifest(), resume=False, result_keys=KEYS)
    with pytest.raises(RunFolderError, match=r"seed: 0 -> 1"):
        with RunFolder(tmp_path) as run:
            run.open(manifest(seed=1), resume=True, result_keys=KEYS)
    # Settings that do not change results (worker count, say) may differ.
    with RunFolder(tmp_path) as run:
        run.open(manifest(workers=4), resume=True, result_keys=KEYS)
    assert json.loads((tmp_path / MANIFEST).read_text())["config"]["workers"] == 4


def test_two_runs_cannot_write_one_folder(tmp_path):
    with RunFolder(tmp_path) as first:
        first.open(manifest(), resume=False, result_keys=KEYS)
        with pytest.raises(RunFolderError, match="another run"):
            RunFolder(tmp_path).open(manifest(), resume=True, result_keys=KEYS)


def test_damage_before_the_last_line_is_an_error_not_silently_dropped(tmp_path):
    with RunFolder(tmp_path) as run:
        run.open(manifest(), resume=False, result_keys=KEYS)
        run.append(episode(0), steps(0))
        run.append(episode(1), steps(1))
    lines = (tmp_path / EPISODES).read_text().splitlines()
    (tmp_path / EPISODES).write_text(lines[0][:10] + "\n" + lines[1] + "\n")
    with pytest.raises(RunFolderError, match="line 1 is not JSON"):
        with RunFolder(tmp_path) as run:
            run.open(manifest(), resume=True, result_keys=KEYS)
