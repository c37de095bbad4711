"""scripts/results_report.py's plumbing, without running an episode: which runs feed which report, and how a
report's table lands in a document between its markers (docs/baselines.md, docs/results-notes.md)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def script():
    spec = importlib.util.spec_from_file_location("results_report", ROOT / "scripts" / "results_report.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses resolve their annotations through it
    spec.loader.exec_module(module)
    return module


def test_the_fit_report_runs_both_shipped_planners_on_their_training_suite(script):
    specs = script.plan_runs(episodes=100, baseline_episodes=50, with_base=False)
    fit = [s for s in specs if "fit" in s.reports]
    assert sorted(s.planner for s in fit) == ["apivot-tiny", "text-tiny"]
    for spec in fit:
        assert spec.reports == ("fit",) and spec.episodes == 100
        assert spec.command[spec.command.index("--suite") + 1] == "containment/train"
    assert not any("train" in s.command[s.command.index("--suite") + 1] for s in specs if "results" in s.reports)


REPORT = """# A report

Success is the share of episodes whose goal holds.

| Planner | Contain Train: success (95 % CI) |
|---|---|
| apivot-tiny (adaptive) | 0.370 [0.280, 0.470] (n=100) |

## Plots
"""


def test_the_table_replaces_what_the_markers_hold_and_nothing_else(script, tmp_path):
    report = tmp_path / "fit" / "report.md"
    report.parent.mkdir()
    report.write_text(REPORT)
    doc = tmp_path / "notes.md"
    start, end = script.FIT_MARKS
    doc.write_text(f"before\n{start}\nan old table\n{end}\nafter\n")
    script.copy_table_into(report, doc, script.FIT_MARKS)
    text = doc.read_text()
    assert text.startswith("before\n" + start) and text.endswith(end + "\nafter\n")
    assert "an old table" not in text
    assert "| apivot-tiny (adaptive) | 0.370 [0.280, 0.470] (n=100) |" in text
    assert "[fit/report.md](fit/report.md)" in text and "## Plots" not in text
    script.copy_table_into(report, doc, script.FIT_MARKS)  # again: the same document, not a second table
    assert doc.read_text() == text


def test_a_document_without_the_markers_is_refused_by_name(script, tmp_path):
    report = tmp_path / "report.md"
    report.write_text(REPORT)
    doc = tmp_path / "notes.md"
    doc.write_text("no markers here\n")
    with pytest.raises(SystemExit, match=r"notes\.md has no <!-- fit-report:start -->"):
        script.copy_table_into(report, doc, script.FIT_MARKS)
    assert doc.read_text() == "no markers here\n"


def test_the_ood_report_runs_four_planners_on_each_within_family_ood_suite(script):
    specs = script.plan_runs(episodes=100, baseline_episodes=50, with_base=False)
    ood = [s for s in specs if "ood" in s.reports]
    suites = {s.command[s.command.index("--suite") + 1] for s in ood}
    assert suites == {"containment/long_horizon", "containment/complex", "sorting/long_horizon", "sorting/complex"}
    for suite in suites:
        cell = [s for s in ood if s.command[s.command.index("--suite") + 1] == suite]
        assert sorted(str(s.planner) for s in cell) == ["None", "apivot-tiny", "fast-downward", "text-tiny"]
    assert all(s.reports == ("ood",) and s.episodes == 100 for s in ood)
    assert len({s.name for s in specs}) == len(specs)  # one folder per run


def test_a_report_with_a_run_not_yet_started_is_not_written(script, tmp_path, capsys):
    specs = script.plan_runs(episodes=100, baseline_episodes=50, with_base=False)
    fit = [s.name for s in specs if "fit" in s.reports]
    (tmp_path / fit[0]).mkdir()
    (tmp_path / fit[0] / "manifest.json").write_text("{}")
    out = tmp_path / "out"
    assert script.missing_runs(tmp_path, specs, "fit") == fit[1:]
    assert script.report(tmp_path, specs, "fit", out, "report.md", "Fit", None) is None
    assert not out.exists()
    assert fit[1] in capsys.readouterr().err
