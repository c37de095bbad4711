"""The project's closed-loop numbers: docs/results.md (issue 6) and the baselines table of docs/baselines.md (issue 7).

    python scripts/results_report.py [--episodes 100] [--baseline-episodes 50] [--runs runs/results]
                                     [--servers 2] [--with-base] [--only NAME ...]

One pool of run folders under --runs feeds both reports:
- results (containment/id, sorting/id, storing_leftovers/id; --episodes each): apivot-tiny in its inference modes
  (adaptive, always, never, and oracle: the visual thoughts replaced by the encoded ground-truth future images),
  text-tiny (the text-finetuning baseline), the expert, and with --with-base the tiny base with no adapter (the
  seed's base-VLM row);
- baselines (containment/id, sorting/id): the expert, Random, Fast Downward, the text-prompt tiny (text-tiny), and
  VLM-TAMP-style and Reflect-VLM-style (five actions imagined in the simulator, one reflection) with text-tiny as
  their VLM (--baseline-episodes each; the expert and text-tiny runs are shared);
- fit (containment/train, --episodes): apivot-tiny (adaptive) and text-tiny on scenes they were trained on, whose
  table goes into docs/results-notes.md between its markers (so into docs/results.md after the main table);
- ood (long_horizon and complex of both training families, --episodes): apivot-tiny (adaptive), text-tiny, Fast
  Downward and the expert, the seed's within-family OOD table; into docs/results-notes.md between its markers too.

A report is written only when every run it covers has a run folder (any number of episodes: the table shows n);
otherwise it is skipped with the names of the missing runs, so a partial `--only` never replaces a document's rows
with fewer.

Every run folder is resumed when it exists, so rerunning continues, and more episodes extend a run. Model runs are
spread over --servers server processes (each hosts the planners the selected runs call, on one torch thread with the
compiled decode step, which falls back to eager decoding where it cannot compile), one run at a time per server. Then
`python -m sim_harness report` writes docs/results.md (with docs/results-notes.md, the discussion, after the table)
and docs/baselines/report.md, whose results table is copied into docs/baselines.md between its markers.
Wall times per run are appended to <runs>/timings.tsv.
"""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PY = sys.executable
PLANNERS = {  # hosted by every server started here
    "apivot-tiny": "checkpoints/apivot-tiny",
    "text-tiny": "checkpoints/text-tiny",
    "tiny-base": "checkpoints/tiny-base",
    "random": "checkpoints/random",
    "fast-downward": "checkpoints/fast-downward",
}
RESULT_SUITES = ("containment/id", "sorting/id", "storing_leftovers/id")
BASELINE_SUITES = ("containment/id", "sorting/id")
FIT_SUITE = "containment/train"  # the instances the shipped datasets were generated from
OOD_SUITES = ("containment/long_horizon", "containment/complex", "sorting/long_horizon", "sorting/complex")
BASELINE_MARKS = ("<!-- baselines-report:start -->", "<!-- baselines-report:end -->")
FIT_MARKS = ("<!-- fit-report:start -->", "<!-- fit-report:end -->")
OOD_MARKS = ("<!-- ood-report:start -->", "<!-- ood-report:end -->")


@dataclass(frozen=True)
class RunSpec:
    name: str  # folder under --runs
    episodes: int
    command: tuple[str, ...]  # python -m sim_harness <command...>, without --endpoint/--episodes/--out
    planner: str | None  # the hosted planner it calls (None: in-process, no server)
    reports: tuple[str, ...]  # "results" and/or "baselines"


def _spec(name: str, suite: str, n: int, reports: tuple[str, ...], planner: str | None, label: str,
          *options: str) -> RunSpec:
    """Run `name` on `suite`: the in-process expert when planner is None, else an eval against the hosted planner."""
    command = ("expert" if planner is None else "eval", "--suite", suite, *options, "--label", label)
    return RunSpec(f"{name}-{suite.replace('/', '-')}", n, command, planner, reports)


def _expert(suite: str, n: int, reports: tuple[str, ...]) -> RunSpec:
    return _spec("expert", suite, n, reports, None, "expert")


def _apivot(mode: str, suite: str, n: int, reports: tuple[str, ...]) -> RunSpec:
    return _spec(f"apivot-{mode}", suite, n, reports, "apivot-tiny", f"apivot-tiny ({mode})", "--mode", mode)


def _text(suite: str, n: int, reports: tuple[str, ...]) -> RunSpec:
    return _spec("text", suite, n, reports, "text-tiny", "text-tiny (text SFT)")


def _fast_downward(suite: str, n: int, reports: tuple[str, ...]) -> RunSpec:
    return _spec("fast-downward", suite, n, reports, "fast-downward", "Fast Downward")


def plan_runs(episodes: int, baseline_episodes: int, with_base: bool) -> list[RunSpec]:
    runs = []
    for suite in RESULT_SUITES:
        both = suite in BASELINE_SUITES
        shared = ("results", "baselines") if both else ("results",)
        n = max(episodes, baseline_episodes) if both else episodes
        runs.append(_expert(suite, n, shared))
        for mode in ("adaptive", "always", "never", "oracle"):  # oracle: ground-truth future images (privileged)
            runs.append(_apivot(mode, suite, episodes, ("results",)))
        runs.append(_text(suite, n, shared))
        if with_base:
            runs.append(_spec("base", suite, episodes, ("results",), "tiny-base", "tiny base (no SFT)"))
    runs += [_apivot("adaptive", FIT_SUITE, episodes, ("fit",)), _text(FIT_SUITE, episodes, ("fit",))]
    for suite in OOD_SUITES:
        runs += [_expert(suite, episodes, ("ood",)), _apivot("adaptive", suite, episodes, ("ood",)),
                 _text(suite, episodes, ("ood",)), _fast_downward(suite, episodes, ("ood",))]
    for suite in BASELINE_SUITES:
        baselines = ("baselines",)
        runs += [
            _spec("random", suite, baseline_episodes, baselines, "random", "random"),
            _fast_downward(suite, baseline_episodes, baselines),
            _spec("vlm-tamp", suite, baseline_episodes, baselines, "text-tiny", "VLM-TAMP-style (text-tiny)",
                  "--harness-planner", "vlm_tamp"),
            _spec("reflect-vlm", suite, baseline_episodes, baselines, "text-tiny", "Reflect-VLM-style (text-tiny)",
                  "--harness-planner", "reflect_vlm"),
        ]
    return runs


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def start_server(log: Path, planners: list[str]) -> tuple[subprocess.Popen, str]:
    port = free_port()
    args = [PY, "-m", "server", "--port", str(port), "--torch-threads", "1", "--compile-decode", "--log-level", "warning"]
    for name in planners:
        args += ["--checkpoint", f"{name}={PLANNERS[name]}"]
    return subprocess.Popen(args, cwd=ROOT, stdout=log.open("ab"), stderr=subprocess.STDOUT), f"http://127.0.0.1:{port}"


def execute(spec: RunSpec, runs: Path, endpoint: str | None) -> None:
    out = runs / spec.name
    resume = ["--resume"] if (out / "manifest.json").is_file() else []
    server = ["--endpoint", endpoint, "--planner", spec.planner, "--ready-timeout-s", "600"] if spec.planner else []
    command = [PY, "-m", "sim_harness", *spec.command, *server, "--episodes", str(spec.episodes), "--workers", "1",
               "--out", str(out), "--no-progress", *resume]
    started = time.perf_counter()
    subprocess.run(command, cwd=ROOT, check=True)
    with (runs / "timings.tsv").open("a") as fh:
        fh.write(f"{spec.name}\t{spec.episodes}\t{time.perf_counter() - started:.0f}\n")


def missing_runs(runs: Path, specs: list[RunSpec], which: str) -> list[str]:
    """The runs of report `which` that have no run folder yet."""
    return [s.name for s in specs if which in s.reports and not (runs / s.name / "manifest.json").is_file()]


def report(runs: Path, specs: list[RunSpec], which: str, out: Path, markdown: str, title: str,
           notes: Path | None) -> Path | None:
    """Write report `which` from its run folders; None (and why, on stderr) when one of them does not exist."""
    missing = missing_runs(runs, specs, which)
    if missing:
        print(f"{which} report not written (its documents keep their tables): no run folder for "
              f"{', '.join(missing)} under {runs}", file=sys.stderr)
        return None
    folders = [str(runs / s.name) for s in specs if which in s.reports]
    subprocess.run([PY, "-m", "sim_harness", "report", *folders, "--out", str(out), "--markdown", markdown,
                    "--title", title, *(["--notes", str(notes)] if notes and notes.is_file() else [])],
                   cwd=ROOT, check=True)
    return out / markdown


def copy_table_into(report_md: Path, doc: Path, marks: tuple[str, str]) -> None:
    """The report's first table (with the sentence that explains it) replaces what `doc` holds between the
    markers."""
    lines = report_md.read_text().splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("Success is the share"))
    end = next(i for i in range(start + 2, len(lines)) if lines[i].startswith("|") and not lines[i + 1].startswith("|"))
    head, found, rest = doc.read_text().partition(marks[0])
    if not found:
        raise SystemExit(f"{doc} has no {marks[0]} ... {marks[1]} block for the table")
    _, _, tail = rest.partition(marks[1])
    link = os.path.relpath(report_md, doc.parent)
    body = "\n".join([marks[0], f"By `scripts/results_report.py`; runs and plots: [{link}]({link}).", "",
                      *lines[start : end + 1], marks[1]])
    tmp = doc.with_name(doc.name + ".tmp")
    tmp.write_text(head + body + tail)
    os.replace(tmp, doc)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--baseline-episodes", type=int, default=50)
    parser.add_argument("--runs", type=Path, default=ROOT / "runs" / "results")
    parser.add_argument("--servers", type=int, default=2)
    parser.add_argument("--with-base", action="store_true", help="also the tiny base with no adapter")
    parser.add_argument("--only", nargs="+", help="run only these run names (the reports still cover all)")
    parser.add_argument("--report-only", action="store_true", help="run nothing; write the reports from the runs")
    args = parser.parse_args()
    args.runs.mkdir(parents=True, exist_ok=True)
    specs = plan_runs(args.episodes, args.baseline_episodes, args.with_base)
    unknown = set(args.only or ()) - {s.name for s in specs}
    if unknown:
        parser.error(f"unknown run names: {', '.join(sorted(unknown))}")
    todo = [] if args.report_only else [s for s in specs if not args.only or s.name in args.only]

    for spec in (s for s in todo if s.planner is None):
        execute(spec, args.runs, None)
    served = [s for s in todo if s.planner is not None]
    if served:
        hosted = sorted({s.planner for s in served}, key=list(PLANNERS).index)
        servers = [start_server(args.runs / f"server-{i}.log", hosted) for i in range(args.servers)]
        try:
            def lane(i: int) -> None:
                for spec in served[i :: len(servers)]:
                    execute(spec, args.runs, servers[i][1])

            with ThreadPoolExecutor(len(servers)) as pool:
                for future in [pool.submit(lane, i) for i in range(len(servers))]:
                    future.result()
        finally:
            for process, _ in servers:
                process.terminate()
                try:
                    process.wait(timeout=30)
                except subprocess.TimeoutExpired:  # stuck in a warm-up or a long call: its results are not needed
                    process.kill()
                    process.wait()

    notes = ROOT / "docs" / "results-notes.md"
    for which, folder, title, marks in (
            ("fit", "fit", "Fit: the tiny planners on scenes they were trained on", FIT_MARKS),
            ("ood", "ood", "Within-family out-of-distribution suites", OOD_MARKS)):
        written = report(args.runs, specs, which, ROOT / "docs" / folder, "report.md", title, None)
        if written:
            copy_table_into(written, notes, marks)
    report(args.runs, specs, "results", ROOT / "docs", "results.md", "Results: the tiny planners in the closed loop",
           notes)  # after the notes' tables, which it includes
    baselines = report(args.runs, specs, "baselines", ROOT / "docs" / "baselines", "report.md",
                       "Baselines behind the /plan contract", None)
    if baselines:
        copy_table_into(baselines, ROOT / "docs" / "baselines.md", BASELINE_MARKS)


if __name__ == "__main__":
    main()
