"""`python -m sim_harness report runs/A runs/B ... --out DIR`: one results table for any runs over any suites,
and the seed's plots.

Every figure is recomputed from each run's episodes.jsonl (and steps.jsonl for the trace analysis), never copied
from a summary, so a report of a resumed or still-running run is exact for the episodes it holds. Runs are grouped
by label (the manifest's, or `DIR=LABEL` on the command line): one table row per label, one column group per
suite, like the seed's Tables 1 and 3; then, per run folder, where its episodes stop (success by the number of goal
objects, and how often a place lands by how many had landed before it). Plots (matplotlib, PNG):
- success_by_occupancy.png — success vs occupancy-ratio bins, one panel per task family, one line per label (seed Fig. 4);
- success_vs_tokens.png — success vs mean completion tokens per planner call, one point per label (seed Fig. 6);
- visual_thoughts_by_constraint.png — for each label whose planner writes reasoning steps, how often a step is
  identified with each constraint type and, of those, how often it carries a visual thought (seed Fig. 7).
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from statistics import fmean
from typing import Optional, Sequence

import numpy as np

from sim_harness.evaluation.constraint_types import CONSTRAINT_TYPES, LABELS, UNCLASSIFIED, constraint_type
from sim_harness.evaluation.records import EpisodeRecord, Manifest
from sim_harness.evaluation.runlog import RunFolderError, read_episodes, read_manifest, read_steps
from sim_harness.evaluation.stats import (place_landing_by_order, place_outcomes, sign_test_p, success_by_goal_objects,
                                         summarize, wilson_interval)

FAMILY_ORDER = ("containment", "sorting", "storing_leftovers")
SPLIT_ORDER = ("id", "long_horizon", "complex", "train")
FAMILY_NAMES = {"containment": "Contain", "sorting": "Sort", "storing_leftovers": "Store"}
SPLIT_NAMES = {"id": "ID", "long_horizon": "long horizon", "complex": "complex", "train": "train"}


class ReportError(Exception):
    """Runs that cannot be reported together as given; the message says which and why."""


@dataclass
class Run:
    path: Path
    label: str
    suite: str
    manifest: Manifest
    episodes: list[EpisodeRecord]


@dataclass
class StepTally:
    """Trace steps of one label by constraint type: how many, and how many carry a visual thought."""

    steps: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    with_visual_thought: dict[str, int] = field(default_factory=lambda: defaultdict(int))

    @property
    def total(self) -> int:
        return sum(self.steps.values())


def load_run(spec: str) -> Run:
    """A run folder, `DIR` or `DIR=LABEL` (the label overrides the manifest's)."""
    path_text, sep, label = spec.partition("=")
    path = Path(path_text)
    try:
        manifest = read_manifest(path)
        episodes = read_episodes(path)
    except RunFolderError as exc:
        raise ReportError(str(exc)) from exc
    if not episodes:
        raise ReportError(f"{path} has no finished episodes yet")
    if any(e.places is None for e in episodes):  # recorded before episodes kept their places: read them from the steps
        steps = defaultdict(list)
        for step in read_steps(path):
            steps[step.episode].append(step)
        episodes = [e if e.places is not None else e.model_copy(update={"places": place_outcomes(steps[e.index])})
                    for e in episodes]
    return Run(path, label if sep else manifest.label, manifest.config["suite"], manifest, episodes)


def load_runs(specs: Sequence[str]) -> list[Run]:
    runs = [load_run(spec) for spec in specs]
    seen: dict[tuple[str, str], Path] = {}
    for run in runs:
        key = (run.label, run.suite)
        if key in seen:
            raise ReportError(
                f"{seen[key]} and {run.path} are both {run.label!r} on {run.suite}; "
                f"name one of them on the command line as DIR=LABEL"
            )
        seen[key] = run.path
    return runs


@dataclass(frozen=True)
class PairedComparison:
    """Two runs on the same instances, episode by episode: where they agree, where each alone succeeds."""

    suite: str
    a: str  # labels
    b: str
    episodes: int  # instances both runs finished
    both: int
    only_a: int
    only_b: int
    neither: int

    @property
    def p_value(self) -> float:
        return sign_test_p(self.only_a, self.only_b)

    def as_dict(self) -> dict:
        n = self.episodes
        return {"suite": self.suite, "a": self.a, "b": self.b, "episodes": n, "both": self.both,
                "only_a": self.only_a, "only_b": self.only_b, "neither": self.neither,
                "success_a": (self.both + self.only_a) / n, "success_b": (self.both + self.only_b) / n,
                "difference": (self.only_a - self.only_b) / n, "sign_test_p": self.p_value}


def compare_runs(a: Run, b: Run) -> PairedComparison:
    """Pair two runs' episodes by instance (the index within one suite and run seed) over those both finished.

    Paired, two planners at 0.32 and 0.35 on the same 100 instances are told apart by the instances only one of
    them solves, which is far less noisy than two Wilson intervals that overlap.
    """
    if a.suite != b.suite:
        raise ReportError(f"{a.path} ran {a.suite} and {b.path} ran {b.suite}: only runs of one suite pair up")
    seeds = {run.path: {e.seed for e in run.episodes} for run in (a, b)}
    if len(seeds[a.path] | seeds[b.path]) != 1:
        raise ReportError(f"{a.path} (seed {sorted(seeds[a.path])}) and {b.path} (seed {sorted(seeds[b.path])}) "
                          f"ran different instances of {a.suite}: their run seeds differ")
    by_index = {e.index: e for e in b.episodes}
    pairs = [(e, by_index[e.index]) for e in a.episodes if e.index in by_index]
    if not pairs:
        raise ReportError(f"{a.path} and {b.path} have no finished episode of the same instance")
    limits = {(ea.max_steps, eb.max_steps) for ea, eb in pairs if ea.max_steps != eb.max_steps}
    if limits:
        got = ", ".join(f"{x} against {y}" for x, y in sorted(limits))
        raise ReportError(f"{a.path} and {b.path} ran with different step limits ({got}): not a paired comparison")
    cells = [(ea.success, eb.success) for ea, eb in pairs]
    return PairedComparison(
        suite=a.suite, a=a.label, b=b.label, episodes=len(pairs),
        both=cells.count((True, True)), only_a=cells.count((True, False)),
        only_b=cells.count((False, True)), neither=cells.count((False, False)),
    )


def _suite_key(suite: str) -> tuple:
    family, _, split = suite.partition("/")
    f = FAMILY_ORDER.index(family) if family in FAMILY_ORDER else len(FAMILY_ORDER)
    s = SPLIT_ORDER.index(split) if split in SPLIT_ORDER else len(SPLIT_ORDER)
    return f, family, s, split


def suite_title(suite: str) -> str:
    family, _, split = suite.partition("/")
    return f"{FAMILY_NAMES.get(family, family)} {SPLIT_NAMES.get(split, split)}".strip()


def _labels(runs: Sequence[Run]) -> list[str]:
    return list(dict.fromkeys(run.label for run in runs))


def _fmt(value: Optional[float], spec: str, missing: str = "—") -> str:
    return missing if value is None else format(value, spec)


def success_cell(summary: dict) -> str:
    lo, hi = summary["ci95"]
    return f"{summary['success_rate']:.3f} [{lo:.3f}, {hi:.3f}] (n={summary['episodes']})"


def results_table(runs: Sequence[Run]) -> str:
    """The main table: per label, average success over the suites and, per suite, success with its 95 % Wilson
    interval, mean completion tokens per call and the visual-thought rate."""
    suites = sorted({run.suite for run in runs}, key=_suite_key)
    by_cell = {(run.label, run.suite): summarize(run.episodes) for run in runs}
    with_avg = len(suites) > 1  # one suite: its column is the average
    header = ["Planner"] + (["Avg success"] if with_avg else [])
    for suite in suites:
        title = suite_title(suite)
        header += [f"{title}: success (95 % CI)", f"{title}: tokens", f"{title}: VT rate"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for label in _labels(runs):
        cells = [by_cell.get((label, suite)) for suite in suites]
        # Like the seed's "Avg": the mean of per-suite success rates, shown only for rows that cover every suite.
        avg = fmean(c["success_rate"] for c in cells) if all(cells) else None
        row = [label] + ([_fmt(avg, ".3f")] if with_avg else [])
        for cell in cells:
            if cell is None:
                row += ["—", "—", "—"]
            else:
                row += [
                    success_cell(cell),
                    _fmt(cell["mean_completion_tokens"], ".0f"),
                    _fmt(cell["visual_thought_rate"], ".1%"),
                ]
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def details_table(runs: Sequence[Run]) -> str:
    """One row per run folder: what ran and how episodes ended."""
    header = ["Run", "Planner", "Suite", "Episodes", "Mean steps", "Calls", "Invalid responses", "Server errors",
              "ms / call", "Failures"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for run in sorted(runs, key=lambda r: (_labels(runs).index(r.label), _suite_key(r.suite))):
        s = summarize(run.episodes)
        planned = run.manifest.config.get("episodes", s["episodes"])
        failures = ", ".join(f"{k} {v}" for k, v in s["failure_reasons"].items()) or "—"
        lines.append("| " + " | ".join([
            f"`{run.path.name}`", run.label, run.suite, f"{s['episodes']}/{planned}", _fmt(s["mean_steps"], ".2f"),
            str(s["planner_calls"]), str(s["invalid_responses"]), str(s["server_errors"]),
            _fmt(s["mean_planner_ms_per_call"], ".0f"), failures,
        ]) + " |")
    return "\n".join(lines)


ORDER_COLUMNS = 4  # place-order columns: 1st, 2nd, 3rd, then every later one together


def _ratio(landed: int, tried: int) -> str:
    return f"{landed}/{tried} ({landed / tried:.2f})" if tried else "—"


def progress_table(runs: Sequence[Run]) -> str:
    """One row per run folder: success by the number of objects the goal moves, and how often a place lands by
    how many of the episode's places had landed before it (where a multi-object episode stops)."""
    sizes = sorted({n for run in runs for n in success_by_goal_objects(run.episodes)})
    orders = ["1st", "2nd", "3rd"][: ORDER_COLUMNS - 1] + [f"{ORDER_COLUMNS}th+"]
    header = ["Run", "Planner", "Suite"] + [f"{n} object{'s' * (n > 1)}" for n in sizes] + [
        f"{o} place lands" for o in orders]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for run in sorted(runs, key=lambda r: (_labels(runs).index(r.label), _suite_key(r.suite))):
        by_size = success_by_goal_objects(run.episodes)
        by_order = place_landing_by_order(run.episodes)
        cells = [_ratio(*by_size[n]) if n in by_size else "—" for n in sizes]
        for k in range(ORDER_COLUMNS):
            group = by_order[k:k + 1] if k < ORDER_COLUMNS - 1 else by_order[k:]
            cells.append(_ratio(sum(ok for ok, _ in group), sum(t for _, t in group)))
        lines.append("| " + " | ".join([f"`{run.path.name}`", run.label, run.suite, *cells]) + " |")
    return "\n".join(lines)


# ----------------------------------------------------------------------------------------------------------------
# Plots


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")  # files only; never a window
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> None:
    """Save through a temporary name, so an interrupted report never leaves a half-written PNG in place."""
    plt = _pyplot()

    tmp = path.with_name(f".{path.name}.tmp")
    fig.savefig(tmp, dpi=120, format="png")
    plt.close(fig)
    tmp.replace(path)


def occupancy_bin_edges(runs: Sequence[Run], n_bins: int) -> Optional[np.ndarray]:
    """Quantile edges over every episode's occupancy ratio, so each bin holds data; None without ratios."""
    ratios = np.array([e.occupancy_ratio for r in runs for e in r.episodes if e.occupancy_ratio is not None])
    if ratios.size == 0:
        return None
    edges = np.unique(np.round(np.quantile(ratios, np.linspace(0, 1, n_bins + 1)), 2))
    if edges.size < 2:
        edges = np.array([ratios.min(), ratios.max() + 1e-9])
    edges[0], edges[-1] = min(edges[0], ratios.min()), max(edges[-1], ratios.max())
    return edges


def _bin_index(value: float, edges: np.ndarray) -> int:
    return int(min(max(np.searchsorted(edges, value, side="right") - 1, 0), len(edges) - 2))


def _family(run: Run) -> str:
    return run.suite.partition("/")[0]


def plot_success_by_occupancy(runs: Sequence[Run], path: Path, n_bins: int = 4) -> bool:
    """One panel per task family, each with its own quantile bins: the families' occupancy ranges hardly overlap
    (storing leftovers sits near 0.66, the id suites near 0.3), so pooled bins would mostly sort by family."""
    families = [f for f in FAMILY_ORDER if any(_family(r) == f for r in runs)]
    families += sorted({_family(r) for r in runs} - set(families))
    panels = [(f, [r for r in runs if _family(r) == f]) for f in families]
    panels = [(f, rs, edges) for f, rs in panels if (edges := occupancy_bin_edges(rs, n_bins)) is not None]
    if not panels:
        return False
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(panels), figsize=(5.2 * len(panels), 4.2), squeeze=False)
    labels = _labels(runs)
    for ax, (family, family_runs, edges) in zip(axes[0], panels):
        n = len(edges) - 1
        x = np.arange(n)
        for k, label in enumerate(labels):
            counts = np.zeros((n, 2), dtype=int)  # successes, episodes
            for run in family_runs:
                if run.label != label:
                    continue
                for e in run.episodes:
                    if e.occupancy_ratio is not None:
                        counts[_bin_index(e.occupancy_ratio, edges)] += (int(e.success), 1)
            keep = counts[:, 1] > 0
            if not keep.any():
                continue
            rates = np.where(keep, counts[:, 0] / np.maximum(counts[:, 1], 1), np.nan)
            intervals = [wilson_interval(int(s), int(t)) or (np.nan, np.nan) for s, t in counts]
            err = np.array([[r - lo, hi - r] for r, (lo, hi) in zip(rates, intervals)]).T
            offset = (k - (len(labels) - 1) / 2) * 0.06
            ax.errorbar(x[keep] + offset, rates[keep], yerr=err[:, keep], marker="o", capsize=3, label=label)
        ax.set_xticks(x, [f"{edges[i]:.2f}–{edges[i + 1]:.2f}" for i in range(n)])
        ax.set_xlabel("occupancy ratio (task objects' footprint ÷ free target area)")
        ax.set_ylabel("success rate")
        ax.set_ylim(-0.02, 1.02)
        ax.set_title(f"{family.replace('_', ' ')}")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle("Success by occupancy ratio, per task family (95 % Wilson intervals)")
    fig.tight_layout()
    _save(fig, path)
    return True


def plot_success_vs_tokens(runs: Sequence[Run], path: Path) -> None:
    plt = _pyplot()

    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for label in _labels(runs):
        s = summarize([e for r in runs if r.label == label for e in r.episodes])
        tokens = s["mean_completion_tokens"] or 0.0
        lo, hi = s["ci95"]
        ax.errorbar([tokens], [s["success_rate"]], yerr=[[s["success_rate"] - lo], [hi - s["success_rate"]]],
                    marker="o", capsize=3, label=label)
        ax.annotate(label, (tokens, s["success_rate"]), textcoords="offset points", xytext=(6, 4), fontsize=8)
    ax.set_xlabel("mean completion tokens per planner call")
    ax.set_ylabel("success rate (all reported suites)")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title("Success vs reasoning cost")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    _save(fig, path)


def tally_constraint_types(runs: Sequence[Run]) -> dict[str, StepTally]:
    """Per label, every reasoning step of every planner call, by the constraint type its text names."""
    tallies: dict[str, StepTally] = {}
    for run in runs:
        finished = {e.index for e in run.episodes}
        for step in read_steps(run.path):
            if step.episode not in finished:
                continue  # steps of an episode that had not finished when the report was written
            for trace_step in step.trace_steps:
                tally = tallies.setdefault(run.label, StepTally())
                kind = constraint_type(trace_step.text)
                tally.steps[kind] += 1
                tally.with_visual_thought[kind] += trace_step.visual_thought
    return {label: t for label, t in tallies.items() if t.total}


def plot_visual_thoughts_by_constraint(tallies: dict[str, StepTally], path: Path) -> None:
    plt = _pyplot()

    unclassified = any(t.steps.get(UNCLASSIFIED) for t in tallies.values())
    kinds = list(CONSTRAINT_TYPES) + ([UNCLASSIFIED] if unclassified else [])
    fig, axes = plt.subplots(1, len(tallies), figsize=(4.8 * len(tallies), 4.2), squeeze=False, sharey=True)
    x = np.arange(len(kinds))
    for ax, (label, tally) in zip(axes[0], tallies.items()):
        identified = [tally.steps.get(k, 0) / tally.total for k in kinds]
        with_vt = [tally.with_visual_thought.get(k, 0) / tally.steps[k] if tally.steps.get(k) else 0.0 for k in kinds]
        ax.bar(x - 0.2, identified, 0.4, color="tab:blue", label="share of steps with this constraint")
        ax.bar(x + 0.2, with_vt, 0.4, color="tab:green", label="of those, share with a visual thought")
        ax.set_xticks(x, [LABELS[k] for k in kinds], rotation=25, ha="right", fontsize=8)
        ax.set_title(f"{label} ({tally.total} steps)", fontsize=9)
        ax.set_ylim(0, 1.05)
        ax.grid(axis="y", alpha=0.3)
    axes[0][0].set_ylabel("share")
    axes[0][0].legend(fontsize=7, loc="upper left")
    fig.suptitle("Visual-thought use by constraint type")
    fig.tight_layout()
    _save(fig, path)


def constraint_table(tallies: dict[str, StepTally]) -> str:
    kinds = list(CONSTRAINT_TYPES) + [UNCLASSIFIED]
    header = ["Planner", "Steps"] + [LABELS[k] for k in kinds]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for label, t in tallies.items():
        cells = []
        for k in kinds:
            n = t.steps.get(k, 0)
            cells.append(f"{n / t.total:.1%} ({t.with_visual_thought.get(k, 0) / n:.0%} VT)" if n else "—")
        lines.append("| " + " | ".join([label, str(t.total)] + cells) + " |")
    return "\n".join(lines)


# ----------------------------------------------------------------------------------------------------------------


def write_report(
    specs: Sequence[str], out: Path, *, markdown_name: str = "report.md", title: str = "Closed-loop results",
    occupancy_bins: int = 4, notes: Optional[Path] = None,
) -> Path:
    """Write the markdown report and its plots into `out`; returns the markdown file's path.

    ``notes`` is a markdown file placed right after the results table (a discussion of the numbers), so a report
    that is written again keeps it.
    """
    if not specs:
        raise ReportError("give at least one run folder")
    if notes is not None and not notes.is_file():
        raise ReportError(f"--notes {notes}: no such file")
    runs = load_runs(specs)
    out.mkdir(parents=True, exist_ok=True)
    parts = [
        f"# {title}",
        "",
        "Success is the share of episodes whose goal holds in the simulator at the end, with its 95 % Wilson "
        "interval and episode count; *tokens* is the mean number of completion tokens (reasoning trace, visual "
        "thoughts and answer) per planner call; *VT rate* is the share of reasoning-trace steps that carry a "
        "visual thought (— for planners that write no trace). *Avg success* is the mean over the table's suites, "
        "for rows that have all of them.",
        "",
        results_table(runs),
        "",
        *([notes.read_text(encoding="utf-8").strip(), ""] if notes is not None else []),
        "## Runs",
        "",
        details_table(runs),
        "",
        "## Where episodes stop",
        "",
        "Success by the number of objects the goal moves (successes / episodes; — where a run did not record it), "
        "and the share of places that land by how many of the episode's places had landed before: a planner that "
        "places into an empty target but not beside what it already put there falls from the first column to the "
        "second.",
        "",
        progress_table(runs),
        "",
        "## Plots",
        "",
    ]
    if plot_success_by_occupancy(runs, out / "success_by_occupancy.png", occupancy_bins):
        parts += ["![Success by occupancy ratio](success_by_occupancy.png)", ""]
    else:
        parts += ["(No run records occupancy ratios, so there is no occupancy plot.)", ""]
    plot_success_vs_tokens(runs, out / "success_vs_tokens.png")
    parts += ["![Success vs tokens](success_vs_tokens.png)", ""]
    tallies = tally_constraint_types(runs)
    if tallies:
        plot_visual_thoughts_by_constraint(tallies, out / "visual_thoughts_by_constraint.png")
        parts += [
            "### Visual-thought use by constraint type",
            "",
            "Every reasoning step of every planner call, typed by the constraint its text names (the sentence "
            "naming the key constraint when there is one); each cell is the share of steps of that type and, in "
            "brackets, the share of those with a visual thought.",
            "",
            constraint_table(tallies),
            "",
            "![Visual-thought use by constraint type](visual_thoughts_by_constraint.png)",
            "",
        ]
    path = out / markdown_name
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text("\n".join(parts), encoding="utf-8")
    tmp.replace(path)
    return path
