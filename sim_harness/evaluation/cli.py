"""The evaluator's commands `eval`, `expert` and `report`, added to the harness's typer app on import
(`sim_harness.cli` imports this module before it runs)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, List, Optional

import typer

from sim_harness.cli import app

from .loop import EpisodeLimits
from .planners import PlannerConfig, PlannerConfigError, planner_kinds
from .runlog import RunFolderError
from .runner import EvalConfig, EvalError, run_eval

DEFAULTS = PlannerConfig()
_LIMIT_DEFAULTS = EpisodeLimits()


def _parse_options(pairs: List[str]) -> dict[str, str]:
    options = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise typer.BadParameter(f"expected KEY=VALUE, got {pair!r}", param_hint="--option")
        options[key] = value
    return options


def _fmt(value: Optional[float], spec: str) -> str:
    return "—" if value is None else format(value, spec)


def summary_line(summary: dict) -> str:
    ci = summary["ci95"]
    success = (
        f"{summary['success_rate']:.3f} [{ci[0]:.3f}, {ci[1]:.3f}]" if summary["success_rate"] is not None else "—"
    )
    return (
        f"{summary['label']} on {summary['suite']}: success {success} (n={summary['episodes']}"
        f"{'' if summary['complete'] else ' of ' + str(summary['episodes_planned'])}), "
        f"mean steps {_fmt(summary['mean_steps'], '.2f')}, "
        f"tokens/call {_fmt(summary['mean_completion_tokens'], '.0f')}, "
        f"visual-thought rate {_fmt(summary['visual_thought_rate'], '.1%')}, "
        f"server errors {summary['server_errors']}, unsettled {summary['unsettled']}, "
        f"repeated failures {summary['repeated_failures']}"
    )


def _run(config: EvalConfig) -> None:
    try:
        summary = run_eval(config)
    except (EvalError, PlannerConfigError, RunFolderError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2)
    except KeyboardInterrupt:
        typer.echo(f"\ninterrupted; finished episodes are kept in {config.out} — continue with --resume", err=True)
        raise typer.Exit(130)
    typer.echo(summary_line(summary))
    typer.echo(f"wrote {config.out}/summary.json")


# Options shared by `eval` and `expert`.
SuiteOpt = Annotated[str, typer.Option(help="Suite to run, e.g. containment/id.")]
OutOpt = Annotated[Path, typer.Option(help="Run folder (manifest.json, steps.jsonl, episodes.jsonl, summary.json).")]
EpisodesOpt = Annotated[int, typer.Option(help="Episodes: indices 0..N-1 of the suite.")]
SeedOpt = Annotated[int, typer.Option(help="Run seed; instance i is make_instance(suite, i, seed).")]
WorkersOpt = Annotated[int, typer.Option(help="Worker processes, each with its own PyBullet env.")]
ResumeOpt = Annotated[bool, typer.Option(help="Continue a run folder, skipping its finished episodes.")]
LabelOpt = Annotated[Optional[str], typer.Option(help="Row name in reports (default: the planner's name [and mode]).")]
MaxStepsOpt = Annotated[Optional[int], typer.Option(help="Step limit per episode (default: 2 x expert plan + 4).")]
TimeoutOpt = Annotated[float, typer.Option(help="Wall-time limit per episode, in seconds.")]
ImageSizeOpt = Annotated[int, typer.Option(help="Observation image side in pixels.")]
ProgressOpt = Annotated[bool, typer.Option(help="Show the live progress bar.")]
RayOpt = Annotated[Optional[str], typer.Option(
    metavar="ADDRESS",
    help="Run each episode as a Ray task (pip install '.[ray]'): 'local' starts Ray on this machine with --workers "
         "CPUs, 'auto' joins the cluster this machine is in (ray start), or host:6379 / ray://host:10001. "
         "--workers is then the number of episodes in flight.")]


@app.command("eval")
def eval_command(
    suite: SuiteOpt,
    out: OutOpt,
    endpoint: Annotated[List[str], typer.Option(
        help="Base URL of a /plan server: http://127.0.0.1:8000; repeat it for several servers hosting the same "
             "checkpoint (each call goes to the least loaded one that answers).")] = [],
    planner: Annotated[Optional[str], typer.Option(help="Hosted planner name; default: the server's.")] = None,
    api_key: Annotated[Optional[str], typer.Option(envvar="APIVOT_API_KEY", help="Bearer key of the server.")] = None,
    mode: Annotated[str, typer.Option(help="Visual-thought mode: adaptive | always | never | oracle (privileged: each call "
                                           "carries the expert's future images).")] = DEFAULTS.mode,
    harness_planner: Annotated[str, typer.Option(
        help="Harness-side planner: 'endpoint' (a /plan server), 'expert', or a registered baseline.")] = "endpoint",
    option: Annotated[List[str], typer.Option(help="KEY=VALUE setting for a harness-side planner; repeatable.")] = [],
    episodes: EpisodesOpt = 100,
    seed: SeedOpt = 0,
    workers: WorkersOpt = 2,
    resume: ResumeOpt = False,
    label: LabelOpt = None,
    max_steps: MaxStepsOpt = None,
    episode_timeout_s: TimeoutOpt = _LIMIT_DEFAULTS.episode_timeout_s,
    image_size: ImageSizeOpt = _LIMIT_DEFAULTS.image_size,
    max_new_tokens: Annotated[int, typer.Option(help="Generation limit per call.")] = DEFAULTS.max_new_tokens,
    temperature: Annotated[float, typer.Option(help="Sampling temperature (0: greedy).")] = DEFAULTS.temperature,
    request_timeout_s: Annotated[float, typer.Option(help="HTTP timeout per call.")] = DEFAULTS.request_timeout_s,
    endpoint_timeout_s: Annotated[float, typer.Option(
        help="Stop the run (resumable with --resume) once the endpoint has been unreachable or answering 5xx for "
             "this many seconds; shorter outages are retried with backoff.")] = DEFAULTS.endpoint_timeout_s,
    ready_timeout_s: Annotated[float, typer.Option(help="Wait for a loading server.")] = DEFAULTS.ready_timeout_s,
    progress: ProgressOpt = True,
    ray: RayOpt = None,
) -> None:
    """Closed-loop evaluation of a planner on a suite (receding horizon: execute the first action, re-observe)."""
    if mode not in ("adaptive", "always", "never", "oracle"):
        raise typer.BadParameter(f"must be adaptive, always, never or oracle, not {mode!r}", param_hint="--mode")
    if harness_planner not in planner_kinds():
        raise typer.BadParameter(
            f"unknown harness-side planner {harness_planner!r}; known: {', '.join(planner_kinds())}",
            param_hint="--harness-planner",
        )
    _run(EvalConfig(
        suite=suite, episodes=episodes, out=out, seed=seed, workers=workers, resume=resume,
        harness_planner=harness_planner, label=label, progress=progress, ray=ray,
        planner=PlannerConfig(
            endpoints=tuple(endpoint), planner=planner, api_key=api_key, mode=mode, max_new_tokens=max_new_tokens,
            temperature=temperature, request_timeout_s=request_timeout_s, endpoint_timeout_s=endpoint_timeout_s,
            ready_timeout_s=ready_timeout_s, options=_parse_options(option),
        ),
        limits=EpisodeLimits(max_steps=max_steps, episode_timeout_s=episode_timeout_s, image_size=image_size),
    ))


@app.command("expert")
def expert_command(
    suite: SuiteOpt,
    out: OutOpt,
    episodes: EpisodesOpt = 100,
    seed: SeedOpt = 0,
    workers: WorkersOpt = 2,
    resume: ResumeOpt = False,
    label: LabelOpt = None,
    max_steps: MaxStepsOpt = None,
    episode_timeout_s: TimeoutOpt = _LIMIT_DEFAULTS.episode_timeout_s,
    image_size: ImageSizeOpt = _LIMIT_DEFAULTS.image_size,
    progress: ProgressOpt = True,
    ray: RayOpt = None,
) -> None:
    """The privileged expert through the same closed loop, writing the same files as `eval`."""
    _run(EvalConfig(
        suite=suite, episodes=episodes, out=out, seed=seed, workers=workers, resume=resume,
        harness_planner="expert", label=label, progress=progress, ray=ray,
        limits=EpisodeLimits(max_steps=max_steps, episode_timeout_s=episode_timeout_s, image_size=image_size),
    ))


@app.command("report")
def report_command(
    runs: List[str] = typer.Argument(..., help="Run folders, each DIR or DIR=LABEL."),
    out: Path = typer.Option(..., help="Folder for the markdown report and its PNG plots."),
    markdown: str = typer.Option("report.md", help="File name of the markdown report inside --out."),
    title: str = typer.Option("Closed-loop results", help="Heading of the report."),
    occupancy_bins: int = typer.Option(4, help="Occupancy-ratio bins of the Fig. 4 plot (quantiles)."),
    notes: Optional[Path] = typer.Option(None, help="Markdown file placed after the results table (a discussion)."),
) -> None:
    """One table over any runs and suites (one row per planner label, one column group per suite) and plots."""
    from sim_harness.report import ReportError, write_report

    try:
        path = write_report(runs, out, markdown_name=markdown, title=title, occupancy_bins=occupancy_bins,
                            notes=notes)
    except ReportError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2)
    typer.echo(f"wrote {path}")


@app.command("compare")
def compare_command(
    run_a: str = typer.Argument(..., help="Run folder A, DIR or DIR=LABEL."),
    run_b: str = typer.Argument(..., help="Run folder B, DIR or DIR=LABEL, on the same suite and seed."),
) -> None:
    """Two runs paired by instance: episodes only one of them solves, and the exact sign test over those."""
    import json

    from sim_harness.report import ReportError, compare_runs, load_run

    try:
        result = compare_runs(load_run(run_a), load_run(run_b))
    except ReportError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2)
    row = result.as_dict()
    typer.echo(f"{result.suite}, {result.episodes} instances both finished: {result.a} {row['success_a']:.2f}, "
               f"{result.b} {row['success_b']:.2f}; both {result.both}, only {result.a} {result.only_a}, "
               f"only {result.b} {result.only_b}, neither {result.neither}; sign test p = {result.p_value:.3f}")
    typer.echo(json.dumps(row))
